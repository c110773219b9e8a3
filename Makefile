# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# The virtual environment lives in .venv; it is (re)installed only when pyproject.toml changes.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO   ?= runs/demo

.PHONY: demo test test-fast lint install clean-demo

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first, pinned: pip takes the CPU wheel on this machine's disk.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/dogmflow demo --out $(DEMO)

# Two test processes, a test file each at a time (pytest-xdist), in the order tests/conftest.py
# gives (FIRST_FILES); PARALLEL= runs them in one.
PARALLEL ?= -n 2 --dist loadfile --no-loadscope-reorder

test: $(STAMP) lint
	$(PY) -m pytest -q $(PARALLEL)

# The edit-test loop: everything but the end-to-end tests marked slow (under 60 s).
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow" $(PARALLEL)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

clean-demo:
	rm -rf $(DEMO)
