"""Shared fixtures: the real datasets of ../shared/data (override with VITRINA_DATA); one headless Chromium
for every browser test (Playwright's sync API allows one instance per process).

Under pytest-xdist (``make test`` runs ``-n 2``) each worker gets its share of the cores for torch, OpenMP
and Numba, set here before any test module imports them: two workers each on two threads of a 2-core
machine would only fight over the cores."""
import os
from pathlib import Path

import pytest

if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    _threads = max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(_var, str(_threads))

DATA = Path(os.environ.get("VITRINA_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.fail(f"test data not found at {DATA}: check out ../shared beside the repo or set VITRINA_DATA")
    return DATA


CHROMIUM = Path("/usr/bin/chromium")
BROWSER_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]  # WebGL2 in software: no GPU here


@pytest.fixture(scope="session")
def browser():
    if not CHROMIUM.exists():
        pytest.fail("no /usr/bin/chromium: run scripts/system-deps.sh test (make test does)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS)
        yield chromium
        chromium.close()
