"""Where the copied real frames live (tests/fixtures/real, see its NOTICE.md)."""

from pathlib import Path

REAL = Path(__file__).resolve().parents[1] / "fixtures" / "real"
NUSCENES_DEMO = REAL / "nuscenes_demo"
KITTI = REAL / "kitti"
