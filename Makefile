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

# kinecal's modules compiled to bytecode, as pip does for what it installs from a wheel: an editable install leaves
# the tree uncompiled, and where PYTHONDONTWRITEBYTECODE is set every kinecal process (a command; each of the CLI
# tests' subprocesses) recompiles what it imports (~60 of the ~90 files for a calibration), ~0.1-0.25 s of CPU.
# Only files changed since are recompiled; a stale .pyc is never used (checked by the source's mtime and size).
BYTECODE := $(BIN)/python -m compileall -q --invalidation-mode timestamp models problems solvers studies

demo: $(STAMP)
	@$(BYTECODE)
	$(BIN)/kinecal calibrate --out kinecal-out/demo

test: $(STAMP)
	@$(BYTECODE)
	$(BIN)/python -m pytest -q -n 2 --durations=15 tests

clean:
	rm -rf kinecal-out .pytest_cache

# make mutation: every mutmut mutant of MUTATE against the tests that execute its line (tests/mutation/run.py: one
# coverage pass of MUTATION_TESTS with per-test contexts maps lines to tests; mutants go into package copies under
# .mutation/, never the tree; JOBS workers; results in .mutation/results.json, a rerun resumes). Not in CI: hours
# for the whole set on 2 cores; narrow it, e.g. make mutation MUTATE=solvers/nlp.py MUTATION_TESTS=tests/test_nlp_solver.py.
# Summary: $(BIN)/python tests/mutation/run.py --mutate FILE --summary; one mutant: --show FILE:ID. Reviewed in
# tests/MUTANTS.md. MUTATION_ARGS passes more options (--ids 55-149, --retry survived, --extra TESTS; see --help).
MUTATE ?= solvers/,problems/,studies/calibration.py
MUTATION_TESTS ?= tests
JOBS ?= 2
MUTATION_ARGS ?=
.PHONY: mutation
mutation: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[test,dask,xacro,mutation]'
	nice -n 19 $(BIN)/python tests/mutation/run.py --mutate '$(MUTATE)' --tests $(MUTATION_TESTS) --jobs $(JOBS) \
	    $(MUTATION_ARGS)
