# The two commands of the README: `make train` runs the main job, `make test` the tests.
# Each builds the virtual environment .venv on first use (the CPU build of torch, then the
# package with its extras) and reuses it afterwards; the install is redone when
# pyproject.toml changes (the stamp file is older) or .venv is removed.
#
#   make train ARGS="loss.kind=baseline out=outputs/baseline"   # options of recipes/train_worldmodel.py
#   make test PYTEST_ARGS="tests/test_actions.py"          # default: the whole suite

PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
EXTRAS ?= test,metaworld,robonet
ARGS ?=
PYTEST_ARGS ?=

BIN := $(VENV)/bin
STAMP := $(VENV)/.coco_rl-installed

.PHONY: help train test install
.DEFAULT_GOAL := help

help:
	@echo "make train [ARGS='key=value ...']   the main job (recipes/train_worldmodel.py; ARGS=help=true lists the options)"
	@echo "make test [PYTEST_ARGS='...']       the tests (pytest)"
	@echo "make install                        only the set-up of $(VENV)"

install: $(STAMP)

# torch first, pinned: the CPU build (an unpinned torch pulls the multi-GB CUDA build)
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install $(TORCH)
	$(BIN)/python -m pip install -e ".[$(EXTRAS)]"
	touch $@

train: $(STAMP)
	$(BIN)/python recipes/train_worldmodel.py $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)
