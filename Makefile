# The two commands: `make demo` and `make test`. Each creates .venv/ on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SHELL  := /bin/bash
.SHELLFLAGS := -eo pipefail -c
# pip's notes about this machine's optional local package folders are noise; failures still fail.
QUIET  := 2>&1 | { grep -v "is ignored: it is neither" || true; }

.PHONY: setup test demo bench clean

setup: $(STAMP)

# torch first and pinned: any looser requirement resolves to a multi-GB CUDA build (docs/benchmarks.md, Platform).
$(STAMP): pyproject.toml scripts/system-deps.sh
	@scripts/system-deps.sh test
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet torch==2.13.0 $(QUIET)
	$(BIN)/python -m pip install --quiet -e '.[test]' $(QUIET)
	$(BIN)/python -c "import torch, vitrina; assert torch.__version__.startswith('2.13.0'); import open3d"
	@touch $(STAMP)

# Two workers (pytest-xdist), each module on one worker so its module fixtures are made once, the
# longest modules first (tests/conftest.py).
TEST_WORKERS ?= 2
test: setup
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadscope --no-loadscope-reorder

demo: setup
	$(BIN)/vitrina demo

bench: setup
	@set -e; for script in bench/*.py; do echo "== $$script"; $(BIN)/python $$script; done

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
