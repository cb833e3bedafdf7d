# Two commands do everything on a fresh machine:
#   make demo   set up .venv and run the node demo on the bundled model and sample clouds
#   make test   set up .venv and run the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup demo test eval bench

setup: $(VENV)/.installed

$(VENV)/.installed: requirements.txt setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $@

demo: setup
	$(VENV)/bin/sc3k-demo

test: setup
	$(PY) -m pytest -q test

eval: setup
	$(VENV)/bin/sc3k-eval --split test --sweeps all --out docs/results
	$(VENV)/bin/sc3k-eval --split test --conditions deployment --out docs/results_deployment

bench: setup
	$(VENV)/bin/sc3k-bench --stream --soak-minutes 10 --out docs/bench
