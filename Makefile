# Quick start: `make demo` then `make test`. Each creates the virtualenv on first use and installs the locked
# package set (constraints.txt), so a fresh checkout installs what the tests and benchmarks ran with.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: install demo test test-slow test-all lock clean

$(STAMP): pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m experiments.train --env point-robot --algo globex --preset cpu --seeds 0 --out runs/demo --overwrite

# The suite, without the tests marked slow (MJX compiles of every robot, the learning run, multi-process workers):
# under 20 minutes from an empty compilation cache on a 2-core CPU. `make test-slow` runs the slow ones alone and
# `make test-all` everything; CI runs `make test` and then `make test-slow`.
test: $(STAMP)
	$(PY) -m pytest -q -m "not slow" tests

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow tests

test-all: $(STAMP)
	$(PY) -m pytest -q tests

# Rewrite the lock from the virtualenv's installed set, after an upgrade that the tests passed with.
lock: $(STAMP)
	{ sed -n '/^#/p' constraints.txt; $(PY) -m pip freeze --exclude-editable | grep '=='; } > constraints.txt.new
	mv constraints.txt.new constraints.txt

clean:
	rm -rf runs .pytest_cache
