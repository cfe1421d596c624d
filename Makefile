# anatomorph — the commands a person needs:
#   make demo   set up (first time) and run the whole pipeline on the built-in demo head
#   make test   set up (first time) and run the test suite
#   make test-fast   the quick subset: no test marked slow (whole models, templates, long
#                    runs) or sources (the pinned wheels, HM08 heads); a few minutes
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test test-fast setup clean-cache bench

setup: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "anatomorph needs Python 3.11, found " + sys.version.split()[0])'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/anatomorph demo

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow and not sources" $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python bench/cache_overhead.py

clean-cache:
	find cache -mindepth 1 -maxdepth 1 ! -name README.md -exec rm -rf {} +
