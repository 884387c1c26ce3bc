import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def kitti_fixture() -> Path:
    """The three real KITTI frames in shared/ (NEUROCS_KITTI_FIXTURE), skipped with a reason when absent."""
    p = Path(os.environ.get("NEUROCS_KITTI_FIXTURE", REPO.parent / "shared" / "fixtures" / "kitti_real"))
    if not (p / "training" / "label_2").is_dir():
        pytest.skip(f"real KITTI fixture not found at {p} (set NEUROCS_KITTI_FIXTURE)")
    return p
