"""Intrinsics: the JSON form round trip, the SR305 readme text, bad files named by file and key.

The real frames live beside the repository in ``../shared/data/sr305_hand_depth`` and are never copied
into it; those tests skip when the folder is absent. Run with ``pytest -s`` to see the measured figures."""

from __future__ import annotations

import pytest
from _sr305 import SR305, needs_sr305

from estimation.depth import SR305_INTRINSICS, IntrinsicsError, load_intrinsics

INTR = SR305_INTRINSICS


def test_intrinsics_json_round_trip(intrinsics_file):
    assert load_intrinsics(intrinsics_file) == INTR


def test_intrinsics_from_dataset_readme_text(tmp_path):
    path = tmp_path / "readme.txt"
    path.write_text("resolution of images is\n640×480 pixels\nprincipal point = (313.683, 242.755)\n"
                    "focal length = 476.007\ndepth unit = 0.125 mm\n", encoding="utf-8")
    assert load_intrinsics(path) == INTR


@needs_sr305
def test_intrinsics_from_shared_readme():
    assert load_intrinsics(SR305 / "readme.txt") == INTR


@pytest.mark.parametrize("content, match", [
    ('{"fx": 1}', "missing key"),
    ('{"fx": -1, "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 4, "depth_scale": 0.001}', "fx must be a positive"),
    ('{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 4.5, "height": 4, "depth_scale": 0.001}', "width"),
    ("{not json", "not valid JSON"),
    ("hello", "lacks principal point"),
])
def test_bad_intrinsics_file(tmp_path, content, match):
    path = tmp_path / ("bad.json" if content.startswith("{") else "bad.txt")
    path.write_text(content, encoding="utf-8")
    with pytest.raises(IntrinsicsError, match=match):
        load_intrinsics(path)
    with pytest.raises(IntrinsicsError, match="not found"):
        load_intrinsics(tmp_path / "missing.json")
