# gom-graph: two commands on a fresh machine.
#   make demo   create .venv, install everything, run the embedded default end to end
#   make test   create .venv, install everything, run the test suite
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: demo test bench env clean

env: $(STAMP)

$(STAMP): pyproject.toml scripts/check_system.sh
	bash scripts/check_system.sh
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build first, so the project's torch range is already satisfied.
	$(PY) -m pip install -q "torch==2.13.0"
	$(PY) -m pip install -q -e ".[dev,ray,shap-e]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/gom-graph demo --output outputs/demo --overwrite

test: $(STAMP)
	OMP_NUM_THREADS=2 $(PY) -m pytest -q -x --durations=15 tests

clean:
	rm -rf $(VENV) outputs
