"""Fixtures of the lifting tests: a forward camera and ray-cast LiDAR scenes (see scene.py)."""

from __future__ import annotations

import pytest

from tests.lifting.scene import forward_camera


@pytest.fixture
def camera():
    return forward_camera()
