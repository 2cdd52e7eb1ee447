# DeepCollide developer tasks; `make help` lists them.
# Every target calls the tools inside $(VENV) by path, so nothing needs activating. Override on the
# command line, e.g. `make test VENV=/opt/venv PYTEST_ARGS="-x tests/core/test_scene.py"`.

SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV ?= .venv
PY ?= python3
BIN := $(VENV)/bin
PYTHON := $(BIN)/python
# Installed on its own, before the package: left to the resolver, `torch>=2.3` would pull
# PyPI's Linux wheel, a CUDA build with ~20 nvidia packages (a 1.6 GB venv). TORCH_INDEX is
# where the CPU wheel lives (PyTorch's CPU index by default); when it does not answer, torch
# comes from pip's configured index instead, and the install says so. TORCH_INDEX= (empty)
# skips the CPU index: e.g. a GPU machine, which wants PyPI's CUDA build.
TORCH_VERSION := 2.13.0
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
CONSTRAINTS := requirements/ci.txt
# Written after a successful install, so `make install` is a no-op until its inputs change.
STAMP := $(VENV)/.deepcollide-installed
# tests/ and benchmarks/ have no __init__.py; package bases make `tests.helpers` one module.
MYPY_PATHS ?= deepcollide_core service worker tests benchmarks
PYTEST_ARGS ?=
IMAGE ?= deepcollide

.PHONY: help install lint format test test-fast demo bench serve worker \
	docker-build docker-build-cuda compose-up compose-down figures

help: ## List the targets
	@awk 'BEGIN {FS = ":.*## "} /^[a-z][a-z-]*:.*## / {printf "  %-18s %s\n", $$1, $$2}' \
		$(MAKEFILE_LIST)

install: $(STAMP) ## Create the venv (VENV), install the pinned CPU torch, then -e .[dev]

$(PYTHON):
	$(PY) -m venv $(VENV)

$(STAMP): pyproject.toml $(CONSTRAINTS) | $(PYTHON)
	@if [ -n "$(TORCH_INDEX)" ] && $(PYTHON) -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=10)' "$(TORCH_INDEX)/torch/" 2>/dev/null; then \
		echo "torch $(TORCH_VERSION) from $(TORCH_INDEX)"; \
		$(PYTHON) -m pip install --no-deps --index-url "$(TORCH_INDEX)" torch==$(TORCH_VERSION); \
	else \
		echo "$(if $(TORCH_INDEX),$(TORCH_INDEX) did not answer,TORCH_INDEX is empty): torch $(TORCH_VERSION) from pip's configured index (on plain PyPI that is the CUDA build)"; \
		$(PYTHON) -m pip install --no-deps torch==$(TORCH_VERSION); \
	fi
	$(PYTHON) -m pip install -c $(CONSTRAINTS) -e '.[dev]'
	@$(PYTHON) -c 'import torch; print("installed torch", torch.__version__, "CUDA", torch.version.cuda or "none")'
	touch $@

lint: ## ruff check, ruff format --check and mypy (every function typed)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy --explicit-package-bases $(MYPY_PATHS)

format: ## Apply ruff's fixes and formatting in place
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

test: ## The whole test suite (extra pytest options via PYTEST_ARGS)
	$(PYTHON) -m pytest -q $(PYTEST_ARGS)

test-fast: ## The suite without tests marked slow
	$(PYTHON) -m pytest -q -m "not slow" $(PYTEST_ARGS)

demo: install ## API + worker, train a small scene through HTTP, print predictions and metrics
	$(PYTHON) benchmarks/demo.py

bench: ## Precision, speed and planning of the default model, the paper setting, work cells (~5 h on 2 cores)
	$(PYTHON) benchmarks/precision.py --obstacles 10 25 60
	$(PYTHON) benchmarks/latency.py --registry benchmarks/out/registry --default-run
	$(PYTHON) benchmarks/planning.py  # precision.py's default models, from benchmarks/out/registry
	$(PYTHON) benchmarks/headline.py
	$(PYTHON) benchmarks/beyond.py
	$(PYTHON) benchmarks/serving.py
	$(PYTHON) benchmarks/edges.py  # a planner's edges and small batches, beside PyBullet
	$(PYTHON) benchmarks/precision.py --seeds 0 --arrangement cell  # work cells: meshes
	$(PYTHON) benchmarks/precision.py --seeds 0 --arrangement cell-points  # and their points
	$(PYTHON) benchmarks/planning.py --arrangement cell --seeds 0 --queries 10 --budget 2
	$(PYTHON) benchmarks/clouds.py --triangles 1000 10000 100000 --train 5000 --epochs 20 --rows 1000
	$(PYTHON) benchmarks/clouds.py --points 1000 10000 100000 --train 5000 --epochs 20 --rows 1000 --calibration 16000
	$(PYTHON) benchmarks/report.py  # docs/PERFORMANCE.md's tables from benchmarks/out/*.json

figures: ## Regenerate docs/figures/scene.png (the paper's seed-0 21-DoF scene) and cell.png (TinyRenderer)
	$(BIN)/deepcollide scene generate --robots 3 --obstacles 25 --seed 0 --out docs/figures/scene-seed0.json
	$(BIN)/deepcollide render docs/figures/scene-seed0.json --out docs/figures/scene.png --width 800 --height 500
	$(BIN)/deepcollide scene generate --robots 2 --obstacles 4 --arrangement cell-points --points 20000 --out /tmp/deepcollide-cell.json
	$(BIN)/deepcollide render /tmp/deepcollide-cell.json --out docs/figures/cell-points.png --width 800 --height 500

serve: ## Start the API (DEEPCOLLIDE_HOST/DEEPCOLLIDE_PORT, default 127.0.0.1:8000)
	$(PYTHON) -m service

worker: ## Start an RQ worker (needs DEEPCOLLIDE_REDIS_URL)
	$(PYTHON) -m worker

docker-build: ## Build the CPU image deepcollide:cpu (name via IMAGE)
	docker build -f docker/Dockerfile -t $(IMAGE):cpu .

docker-build-cuda: ## Build the CUDA image deepcollide:cuda (name via IMAGE)
	docker build -f docker/Dockerfile.cuda -t $(IMAGE):cuda .

compose-up: ## Build and start redis + api + worker in the background (docker compose)
	docker compose up --build --detach

compose-down: ## Stop the compose stack (volumes are kept)
	docker compose down
