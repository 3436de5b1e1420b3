# Two entry points (see README Quickstart): `make demo` and `make test`.
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast bench checks docs venv clean

# The exact versions the suite and benchmarks were run with (constraints.txt; pyproject.toml
# states the ranges a user's install may take).
CONSTRAINTS := constraints.txt

$(STAMP): pyproject.toml $(CONSTRAINTS)
	@command -v $(PY) >/dev/null 2>&1 || { echo "make: $(PY) not found (set PY=python3.x, 3.11 or newer)"; exit 2; }
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c $(CONSTRAINTS) -e ".[test]"
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/epvajax demo --out out

# Whole suite, slow tests included, the `check` tier left out (what CI runs): one pytest process per group of test
# files (the longest first), two at a time (tests/run_groups.py says why; each group prints its summary and the
# target fails if any group fails).
TEST_GROUPS := "tests/test_[g-l]*.py" "tests/test_[c-e]*.py" "tests/test_[a-b]*.py" \
	"tests/test_f*.py" "tests/test_[m-s]*.py" "tests/test_[u-z]*.py" "tests/test_t*.py"
TEST_JOBS ?= 2
test: $(STAMP)
	$(BIN)/python tests/run_groups.py --jobs $(TEST_JOBS) $(TEST_GROUPS)

# Default developer loop: everything but the slow and check markers.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow and not check"

bench: $(STAMP)
	$(BIN)/python benchmarks/level_one.py

# Checks too long for `make test`: the tests marked `check` (known-truth fits and end-to-end
# closed loops on the level-one model, gradient checks of the tuned loops), then the fit's
# Jacobian against central differences at rtol 1e-11 and the 95 % interval coverage over 30
# seeds; each exits non-zero when an assertion fails. Figures in docs/RESULTS.md.
checks: $(STAMP)
	$(BIN)/python -m pytest -q -m check
	$(BIN)/python benchmarks/fit_checks.py jacobian coverage

# The documentation and API reference (mkdocs + mkdocstrings) into site/; warnings fail it.
docs: $(STAMP)
	@$(BIN)/python -c "import mkdocs, mkdocstrings_handlers.python" 2>/dev/null || \
	  $(BIN)/python -m pip install -q -c $(CONSTRAINTS) -e ".[docs]"
	$(BIN)/python -m mkdocs build --strict --site-dir site

clean:
	rm -rf $(VENV) out
