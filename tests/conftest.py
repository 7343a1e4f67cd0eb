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


# The modules by their time on this machine, longest first (pytest --durations): pytest-xdist hands out
# whole modules (make test: --dist loadscope --no-loadscope-reorder) in collection order, and longest-first
# keeps one worker from starting a long module as the other runs out of work. Others follow, as collected.
LONGEST_FIRST = ["test_batch", "test_train", "test_ndc", "test_outputs", "test_capture", "test_train_run",
                 "test_segment", "test_dynamic", "test_asset", "test_bake", "test_fuzz_inputs", "test_viewer",
                 "test_compose", "test_glb_splat", "test_mesh_web", "test_publish", "test_splat", "test_pipeline"]


assert all(Path(__file__).with_name(f"{name}.py").is_file() for name in LONGEST_FIRST), "a renamed test module"


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable: each module keeps its order

