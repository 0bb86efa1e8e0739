# Two commands on a fresh machine:
#   make demo   - set up a local virtual environment and run the demo stack
#   make test   - set up the same environment and run the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
NPM_STAMP := services/stage/web/node_modules/.installed-stamp
POSE_STAMP := $(VENV)/.pose-models-stamp
DEMO_LAUNCH ?= launch/demo.toml
# The demo's profile and performance are generated, not shipped (a few seconds, first run only),
# one set per creature: `make demo CREATURE=spider` (dinosaur, mammoth, shark, spider, fox).
# `make demo TAKE=build/take.mcap` replays another take instead (e.g. `puppet import` output).
CREATURE ?= mammoth
TAKE ?=
DEMO_DIR := build/demo/$(CREATURE)
PUPPET := $(VENV)/bin/puppet
# launch/demo.toml is written for the mammoth; other creatures and takes are `--set` overrides.
DEMO_SETS :=
ifneq ($(CREATURE),mammoth)
DEMO_SETS += --set 'services.*.config.profile=$(DEMO_DIR)/profile.puppet'
DEMO_SETS += --set services.capture.config.replay.path=$(DEMO_DIR)/test-user.mcap
DEMO_SETS += --set services.servo.enabled=false
endif
ifneq ($(TAKE),)
DEMO_SETS += --set 'services.capture.config.replay.path=$(TAKE)'
endif

.PHONY: setup bytecode demo test bench lint clean

$(STAMP): pyproject.toml scripts/setup-system.sh
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "Python 3.11+ is needed"'
	bash scripts/setup-system.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,webcam]'
	touch $(STAMP)

# three.js for the browser stage, from the npm registry, pinned by package-lock.json.
$(NPM_STAMP): services/stage/web/package.json services/stage/web/package-lock.json
	npm ci --prefix services/stage/web --no-audit --no-fund --loglevel=error
	touch $(NPM_STAMP)

# The webcam's lite and heavy pose models (the wheel has only the full one): MediaPipe's npm
# package, pinned by package-lock.json, each file checked against its SHA-256 and copied into
# the venv's mediapipe package (hw/sources/pose_models.py). Nothing is downloaded at run time.
$(POSE_STAMP): $(STAMP) hw/sources/pose-models/package.json hw/sources/pose-models/package-lock.json hw/sources/pose_models.py
	npm ci --prefix hw/sources/pose-models --no-audit --no-fund --loglevel=error
	$(PY) -m hw.sources.pose_models install
	touch $(POSE_STAMP)

setup: $(STAMP) $(NPM_STAMP) $(POSE_STAMP)

# Where PYTHONDONTWRITEBYTECODE is set (this machine's environment sets it), every process would
# compile the project's modules from source at each start: about 0.1 s a service, again on every
# restart and in every stack a test starts. compileall writes them anyway (only what is out of
# date), and Python still reads them with the variable set.
bytecode: setup
	@$(PY) -m compileall -q -j 0 protocol puppetry services hw tools tests bench > /dev/null

demo: bytecode $(DEMO_DIR)/profile.puppet
	$(PUPPET) launch $(DEMO_LAUNCH) $(DEMO_SETS) $(DEMO_ARGS)

# Synthetic designer takes, DESIGN.toml and a labelled naive-user take (seed 0); the labels
# file is written last, so it stands for the whole example.
$(DEMO_DIR)/test-user.labels.csv: | setup
	OPENBLAS_NUM_THREADS=1 $(PUPPET) design example $(CREATURE) -o $(DEMO_DIR) --seed 0

# Written under a temporary name first, so an interrupted fit never leaves a half profile.
$(DEMO_DIR)/profile.puppet: $(DEMO_DIR)/test-user.labels.csv
	OPENBLAS_NUM_THREADS=1 $(PUPPET) design fit $(DEMO_DIR)/DESIGN.toml -o $@.tmp --no-cv -q
	mv $@.tmp $@

test: bytecode
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 $(PY) -m pytest -q $(TEST_ARGS)

bench: bytecode
	$(PY) bench/run_all.py $(BENCH_ARGS)

lint: setup
	$(VENV)/bin/ruff check protocol puppetry services hw tools tests bench
	$(VENV)/bin/mypy protocol puppetry services hw tools

clean:
	rm -rf $(VENV) build .pytest_cache .mypy_cache .ruff_cache
