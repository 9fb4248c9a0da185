# The README's two commands: `make demo` (the main job) and `make test` (the suite).
# Each creates .venv in the repository and installs the package into it first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-fast install clean

# PYTHONWARNINGS on the install: setuptools' build backend prints an "Editable installation"
# notice that reads like an error in the demo's log. pip at -qq prints errors only: an index
# configured on the host without a folder for every package gives one "Location ... is
# ignored" WARNING per package (127 lines in a fresh demo's log), which a user reads as errors.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -qq --upgrade pip
	PYTHONWARNINGS=ignore $(PY) -m pip install -qq -e '.[test,onednn]'
	touch $(STAMP)

install: $(STAMP)

# Two pytest workers (one per core of the CI machine), whole files to a worker so each
# module's shared fixtures are built once; the 15 slowest tests are printed at the end.
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=15 tests

# The inner loop: math, I/O, shapes and the small layers (no training runs), under 2 minutes.
test-fast: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not slow" tests

demo: $(STAMP)
	$(PY) -m stereodiff_jax.cli.demo

clean:
	rm -rf $(VENV) runs .pytest_cache
