# Quick start: `make demo` then `make test`. Each creates the virtualenv on first use and installs the locked
# package set (constraints.txt), so a fresh checkout installs what the tests and benchmarks ran with.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: install demo test lock clean

$(STAMP): pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m experiments.train --env point-robot --algo globex --preset cpu --seeds 0 --out runs/demo --overwrite

test: $(STAMP)
	$(PY) -m pytest -q tests

# Rewrite the lock from the virtualenv's installed set, after an upgrade that the tests passed with.
lock: $(STAMP)
	{ sed -n '/^#/p' constraints.txt; $(PY) -m pip freeze --exclude-editable | grep '=='; } > constraints.txt.new
	mv constraints.txt.new constraints.txt

clean:
	rm -rf runs .pytest_cache
