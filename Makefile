# make demo: create .venv if missing, install kinecal, run the main job (simulated UR5 calibration).
# make test: create .venv if missing, install kinecal with its test and dask extras, run the whole test suite.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -qq --upgrade pip
	$(BIN)/python -m pip install -qq -e '.[test,dask]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/kinecal calibrate --out kinecal-out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q tests

clean:
	rm -rf kinecal-out .pytest_cache
