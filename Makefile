# Two entry points: `make figures` (the paper's figures) and `make test`.
# Both create and reuse a local virtual environment in .venv.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: figures test test-all lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

figures: $(STAMP)
	$(PY) -m paper_figures --out paper_figures/out --readme-copies --force

# The suite runs in TEST_WORKERS processes (pytest-xdist), one test file per process at a
# time, so that a file's module fixtures and compiled programs are made once: compilation,
# most of the suite's time, is single-threaded. `test-all` runs the slow tests the same way
# after the rest.
TEST_WORKERS ?= 2

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow" -n $(TEST_WORKERS) --dist loadfile

test-all: test
	$(PY) -m pytest -q -m slow -n $(TEST_WORKERS) --dist loadfile

lint: $(STAMP)
	$(VENV)/bin/ruff check hosmjax tests experiments paper_figures

bench: $(STAMP)
	$(PY) -m hosmjax bench --force

clean:
	rm -rf $(VENV)
