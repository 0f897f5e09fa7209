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


@pytest.fixture
def no_tactile_env(monkeypatch):
    """Unset every TACTILE_* variable of the calling shell (service settings read them)."""
    for k in list(os.environ):
        if k.startswith("TACTILE_"):
            monkeypatch.delenv(k)


@pytest.fixture(scope="module")
def default_dir(tmp_path_factory):
    """A folder shaped like service/default_model/ with a tiny real checkpoint and three sensors."""
    from support import build_default_model

    return build_default_model(tmp_path_factory.mktemp("default_model"))
