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

# docs/RESULTS.md's result files from the bundled model, then its tables (the quick-recipe and
# airplane rows need their own trainings first: docs/RESULTS.md, Commands)
eval: setup
	$(VENV)/bin/sc3k-eval --split test --conditions deployment --streams --out docs/results_deployment --quiet
	$(VENV)/bin/sc3k-eval --split test --conditions deployment --seed 1 --out docs/results_deployment_seed1 --quiet
	$(VENV)/bin/sc3k-eval --split val --conditions deployment --out docs/results_trust_val --quiet
	$(VENV)/bin/sc3k-eval --model test/fixtures/models/sc3k_bathtub_pca_learned.safetensors --frame-rescore 4 --split test --conditions deployment --out docs/results_deployment_pca_learned --quiet
	if test -f runs/quick/best.safetensors; then $(VENV)/bin/sc3k-eval --model runs/quick/best.safetensors --icp-iters 0 --split test --conditions deployment --out docs/results_deployment_quick --quiet; else echo "quick-recipe row kept: train runs/quick first (docs/RESULTS.md, Commands)"; fi
	$(PY) -m sc3k_core.evaluation.report

bench: setup
	$(VENV)/bin/sc3k-bench --stream --soak-minutes 10 --out docs/bench
