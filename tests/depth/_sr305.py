"""Where the real SR305 depth frames are: beside the repository in ``../shared/data/sr305_hand_depth``, never
copied into it; tests that need them are marked ``needs_sr305`` and skip when the folder is absent."""

from pathlib import Path

import pytest

SR305 = Path(__file__).parents[2].parent / "shared" / "data" / "sr305_hand_depth"
OPEN = SR305 / "20210326-230536"  # the open palm, fingers apart
BENT = SR305 / "20210326-231615"  # the fingers bent
needs_sr305 = pytest.mark.skipif(not SR305.is_dir(), reason=f"SR305 depth frames not found at {SR305}")
