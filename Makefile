# siamdepth: every target works on a fresh clone by itself (each depends on the setup stamp).
# Paths of stage outputs are decided by the stages themselves; this file only calls the CLI.

PYTHON ?= python3
TORCH ?= torch==2.13.0
VENV := .venv
BIN := $(VENV)/bin
SD := $(BIN)/siamdepth
STAMP := $(VENV)/.stamp-setup
MANIFEST ?= data_manifests/synthetic.toml
SYNTH_DIR := data/synthetic
# ingest/sample settings for `make dataset`
PAIRS ?= 4000
# training preset for `make train` (a file in pipeline/configs/)
CONFIG ?= cpu-default
ARCH ?=
VIDEO ?=
CALIB ?=
LAYOUT ?=
CHECKPOINT ?=

.PHONY: setup synth dataset train infer eval demo test lint bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH)"
	$(BIN)/pip install -q -e '.[dev]'
	@# ELAS baseline (optional): libelas needs numpy's headers, so no build isolation.
	-$(BIN)/pip install -q --no-build-isolation pyelas >/dev/null 2>&1 || echo "note: pyelas did not build; ELAS rows will say 'not available'"
	touch $(STAMP)

synth: $(STAMP)
	$(SD) synth --default --out $(SYNTH_DIR)

dataset: synth
	$(SD) dataset --manifest $(MANIFEST) --pairs $(PAIRS)

train: dataset
	$(SD) train --config $(CONFIG) $(if $(ARCH),--arch $(ARCH))

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check pipeline models tests

clean:
	rm -rf cache outputs .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
