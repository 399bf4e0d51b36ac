# Two entry points for a fresh machine: `make demo` (the HIL demo of the thesis
# scenario) and `make test`. Each creates its own virtual environment in .venv.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export OPENBLAS_NUM_THREADS := 1

.PHONY: demo demo-realtime test bench results table docs campaign tune-lyapunov clean

HIL    := $(VENV)/.installed-hil
# the project's bytecode, as pip compiles it into a robot's install: the HIL's robot processes
# run from this tree and start as fast as a robot's only with it (PYTHONDONTWRITEBYTECODE
# environments never write it); recompiles what changed only
COMPILE := $(PY) -m compileall -q -j0 firmware_py drivers estimator controllers hil >/dev/null

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

# the demo needs the HIL extra only; the tests need everything
$(HIL): pyproject.toml | $(VENV)/bin/python
	$(PY) -m pip install --quiet -e '.[hil]'
	touch $(HIL)

$(STAMP): pyproject.toml | $(VENV)/bin/python
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP) $(HIL)

demo: $(HIL)
	$(COMPILE)
	$(PY) -m firmware_py sim hil/scenarios/thesis-fullstack.toml --report out/thesis-fullstack

# the same fleet in real time, one OS process per robot over pseudo-terminals (2 minutes)
demo-realtime: $(HIL)
	$(COMPILE)
	$(PY) -m firmware_py sim hil/scenarios/thesis-fullstack.toml --realtime --report out/thesis-realtime \
	  --run-dir out/thesis-realtime/run

test: $(STAMP)
	$(COMPILE)
	$(PY) -m pytest

bench: $(STAMP)
	$(COMPILE)
	$(PY) -m firmware_py bench sim --json out/bench-sim.json
	$(PY) -m firmware_py bench riccati --json out/bench-riccati.json
	$(PY) -m firmware_py bench runtime --json out/bench-runtime.json

# the docs' result tables: each study's JSON under out/results, its table under docs/results
# (`python -m firmware_py results --list`: the entries, how long each takes, which to run alone)
results: $(STAMP)
	$(COMPILE)
	$(PY) -m firmware_py results

# the truth-mode tables alone: every controller on every shipped scenario, both plants
table: $(STAMP)
	$(PY) -m firmware_py results thesis truth

DOCS_STAMP := $(VENV)/.installed-docs
$(DOCS_STAMP): pyproject.toml | $(VENV)/bin/python
	$(PY) -m pip install --quiet -e '.[docs]'
	touch $(DOCS_STAMP)

# the documentation site (MkDocs), warnings as errors, into out/site
docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir out/site

campaign: $(STAMP)
	$(PY) -m firmware_py campaign hil/campaigns/robustness.toml --json out/campaign-robustness.json \
	  --plots out/campaign-robustness

tune-lyapunov: $(STAMP)
	$(PY) -m firmware_py tune hil/tuning/lyapunov_nn-thesis.toml hil/tuning/lyapunov_nn-lane-change.toml \
	  --controller lyapunov_nn --generations 30 --seed 1 --state out/tune-lyapunov_nn.state \
	  --out out/tuned-lyapunov_nn.toml

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis
