# blind_planner: two commands on a fresh machine.
#   make demo   set up .venv, run the paper's case study (lambda 1 vs 300) and draw its Fig. 1, then the
#               paper-scale uphill route (config/uphill.yaml) the same way
#   make test   set up .venv and run lint + the whole test suite (what CI runs)

PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
PKG_SOURCES := $(shell find blind_planner msg_adapters -name '*.py' 2>/dev/null) $(wildcard config/*.yaml models/*) setup.py setup.cfg package.xml
DEMO_OUT ?= runs/case_study
UPHILL_OUT ?= runs/uphill
PYTEST_ARGS ?=

.PHONY: venv demo test test-long lint clean reliability bench

venv: $(VENV)/.package-stamp

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "make: $(PYTHON) not found (Python 3.11 is required)"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade "pip==26.3" "setuptools==80.9.0" "wheel==0.45.1"

$(VENV)/.deps-stamp: $(PY) requirements.txt requirements-test.txt
	$(PIP) install --quiet -r requirements-test.txt
	@touch $@

# Installed the way colcon installs an ament_python package: the venv is an ament prefix,
# executables go to lib/blind_planner (where `ros2 run` looks), data to share/blind_planner.
$(VENV)/.package-stamp: $(VENV)/.deps-stamp $(PKG_SOURCES)
	@rm -rf build/blind_planner.egg-info
	@mkdir -p build
	$(PY) setup.py --quiet egg_info --egg-base build \
	    install --prefix $(abspath $(VENV)) --single-version-externally-managed \
	    --record build/install_manifest.txt --install-scripts $(abspath $(VENV))/lib/blind_planner \
	    >build/install.log 2>&1 || { cat build/install.log; exit 1; }
	@ln -sf ../lib/blind_planner/blind-planner $(VENV)/bin/blind-planner
	@touch $@

demo: venv
	$(VENV)/bin/blind-planner compare --scenario config/case_study.yaml --lambdas 1 300 --out $(DEMO_OUT)
	$(VENV)/bin/blind-planner plot $(DEMO_OUT) --out $(DEMO_OUT)/figure.png
	$(VENV)/bin/blind-planner compare --scenario config/uphill.yaml --lambdas 1 300 --in-process --out $(UPHILL_OUT)
	$(VENV)/bin/blind-planner plot $(UPHILL_OUT) --out $(UPHILL_OUT)/figure.png

lint: venv
	$(VENV)/bin/ruff check .

test: venv lint
	$(PY) -m pytest -q $(PYTEST_ARGS)

# The slow versions of tests that make test runs on a subset (BLIND_PLANNER_LONG=1): the lambda flip of
# config/lambda_flip.yaml over risk seeds 0-9 x n_samples 2000, 10000 x refit false, true (80 closed loops,
# about 16 minutes; make test flies seeds 0 and 1).
test-long: venv
	BLIND_PLANNER_LONG=1 $(PY) -m pytest -q test/test_lambda_flip.py $(PYTEST_ARGS)

# Every fault and bad input tried, with case counts, outcomes and the loss / shutdown figures over
# seeds -> docs/RELIABILITY.md (slow: the end-to-end tests 20 times in a row alone take about an hour on 2 cores; not part of make test).
reliability: venv
	$(PY) -m blind_planner.tools.reliability_report --out docs/RELIABILITY.md

# Our code against its baseline, in one process on the same inputs -> bench/results.json and the tables of
# docs/PERFORMANCE.md (a few minutes; BENCH_ARGS e.g. --quick or --only blind_facet_nominal).
BENCH_ARGS ?=
bench: venv
	$(PY) -m blind_planner.tools.bench $(BENCH_ARGS)

clean:
	rm -rf build $(VENV) .pytest_cache .ruff_cache
