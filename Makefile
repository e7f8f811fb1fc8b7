# make demo: create .venv if missing, install kinecal, run the main job (simulated UR5 calibration).
# make test: create .venv if missing, install kinecal with its test, dask, xacro and handeye extras, run the whole test suite.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -qq --upgrade pip
	$(BIN)/python -m pip install -qq -e '.[test,dask,xacro,handeye]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/kinecal calibrate --out kinecal-out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --durations=15 tests

clean:
	rm -rf kinecal-out .pytest_cache

# make mutation: mutmut over solvers/, problems/ and the calibrate job, each mutant against MUTATION_TESTS (not in CI:
# hours on 2 cores for the whole set; narrow it, e.g. make mutation MUTATE=problems/loss.py
# MUTATION_TESTS=tests/test_robust.py). Survivors: .venv/bin/mutmut results, .venv/bin/mutmut show ID; reviewed in
# tests/MUTANTS.md. mutmut edits the files in place while it runs: do not edit or commit the tree meanwhile. The
# compiled-code cache is kept across mutants (it is keyed by the generated code: a mutant that changes it compiles anew).
MUTATE ?= solvers/,problems/,studies/calibration.py
MUTATION_TESTS ?= tests
.PHONY: mutation
mutation: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[test,dask,xacro,mutation]'
	-KINECAL_CACHE="$${KINECAL_CACHE:-$(CURDIR)/.mutmut-kinecal-cache}" $(BIN)/mutmut run --paths-to-mutate '$(MUTATE)' \
	    --tests-dir tests --runner '$(BIN)/python -m pytest -x -q -p no:cacheprovider $(MUTATION_TESTS)'
	$(BIN)/mutmut results
