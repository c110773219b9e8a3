# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# The virtual environment lives in .venv; it is (re)installed only when pyproject.toml changes.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO   ?= runs/demo

.PHONY: demo test install clean-demo

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first, pinned: pip takes the CPU wheel on this machine's disk.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/dogmflow demo --out $(DEMO)

test: $(STAMP)
	$(PY) -m pytest -q

clean-demo:
	rm -rf $(DEMO)
