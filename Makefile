# Two commands on a fresh machine:
#   make demo   - set up a local virtual environment and run the demo stack
#   make test   - set up the same environment and run the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
DEMO_LAUNCH ?= launch/demo.toml

.PHONY: setup demo test bench lint clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "Python 3.11+ is needed"'
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(VENV)/bin/puppet launch $(DEMO_LAUNCH) $(DEMO_ARGS)

test: setup
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 $(PY) -m pytest -q $(TEST_ARGS)

bench: setup
	$(PY) bench/run_all.py $(BENCH_ARGS)

lint: setup
	$(VENV)/bin/ruff check protocol puppetry services hw tests bench
	$(VENV)/bin/mypy protocol puppetry

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
