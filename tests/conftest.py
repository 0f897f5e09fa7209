import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = Path(os.environ.get("TACTILE_REAL_DATA", REPO.parent / "shared" / "data" / "tactip_real"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The shared real TacTip sets; tests that need them skip when the folder is absent."""
    if not (REAL_DATA / "cr_tactip" / "targets_images.csv").is_file():
        pytest.skip(f"real TacTip data not found at {REAL_DATA} (set TACTILE_REAL_DATA)")
    return REAL_DATA
