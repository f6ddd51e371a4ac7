"""Fixtures shared by the depth package's tests."""

from __future__ import annotations

import pytest

from estimation.depth import SR305_INTRINSICS, save_intrinsics
from handkin import HandModel

INTR = SR305_INTRINSICS


@pytest.fixture(scope="module")
def hand():
    return HandModel()


@pytest.fixture
def intrinsics_file(tmp_path):
    path = tmp_path / "sr305.json"
    save_intrinsics(path, INTR)
    return path
