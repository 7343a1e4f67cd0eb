"""Shared fixtures: the real datasets of ../shared/data (override with VITRINA_DATA)."""
import os
from pathlib import Path

import pytest

DATA = Path(os.environ.get("VITRINA_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.fail(f"test data not found at {DATA}: check out ../shared beside the repo or set VITRINA_DATA")
    return DATA
