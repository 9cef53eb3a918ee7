# siamdepth: every target works on a fresh clone by itself (each depends on the setup stamp).
# Paths of stage outputs are decided by the stages themselves; this file only calls the CLI.

SHELL := /bin/bash
PYTHON ?= python3
TORCH ?= torch==2.13.0
VENV := .venv
BIN := $(VENV)/bin
SD := $(BIN)/siamdepth
STAMP := $(VENV)/.stamp-setup
# empty = the CLI's default, data_manifests/synthetic.toml (the synthetic set)
MANIFEST ?=
MANIFEST_OPT = $(if $(MANIFEST),--manifest $(MANIFEST))
# ingest/sample settings for `make dataset`
PAIRS ?= 4000
# training preset for `make train` (a file in pipeline/configs/)
CONFIG ?= cpu-default
ARCH ?=
# training overrides on top of CONFIG (empty = the config's): EPOCHS, STEPS (per epoch), WIDTH, LR, and
# OVERRIDES="key=value ..." for any field (`siamdepth train --set`, e.g. OVERRIDES="batch_size=4 optim.lr_step=2")
EPOCHS ?=
STEPS ?=
WIDTH ?=
LR ?=
OVERRIDES ?=
TRAIN_OPT = $(if $(ARCH),--arch $(ARCH)) $(if $(EPOCHS),--epochs $(EPOCHS)) \
  $(if $(STEPS),--steps-per-epoch $(STEPS)) $(if $(WIDTH),--width $(WIDTH)) $(if $(LR),--lr $(LR)) \
  $(foreach o,$(OVERRIDES),--set '$(o)')
VIDEO ?=
CALIB ?=
LAYOUT ?=
CHECKPOINT ?=
# ADAPT=1: adapt the network to each recording first (infer, eval); ADAPT_STEPS=N: its steps
ADAPT ?=
ADAPT_STEPS ?=
ADAPT_OPT = $(if $(ADAPT),--adapt $(if $(ADAPT_STEPS),--adapt-steps $(ADAPT_STEPS)))
# ADAPT_SEEDS=0,1,2 with ADAPT=1 (eval, eval-seeds): each network adapted once per seed, mean and std over them
ADAPT_SEEDS ?=
ADAPT_SEEDS_OPT = $(if $(ADAPT_SEEDS),--adapt-seeds $(ADAPT_SEEDS))
# REFINE_CALLS=N: the refinement's solver calls for the networks' maps (infer, eval; default 6, fewer = faster)
REFINE_CALLS ?=
REFINE_OPT = $(if $(REFINE_CALLS),--refine-calls $(REFINE_CALLS))
# ENGINE=ray: a manifest's recordings as Ray tasks (infer; see README "Bulk processing")
ENGINE ?=
ENGINE_OPT = $(if $(ENGINE),--engine $(ENGINE))

.PHONY: setup synth dataset train infer eval eval-seeds eval-middlebury demo calibrate test test-fast lint bench clean
SPLIT ?=

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH)"
	$(BIN)/pip install -q -e '.[dev,ray]'
	@# ELAS baseline (optional): libelas needs numpy's headers (CPATH, as setuptools ignores CFLAGS for C++), so no build isolation.
	-$(BIN)/pip install -q "setuptools>=70" && CPATH="$$($(BIN)/python -c 'import numpy; print(numpy.get_include())')" $(BIN)/pip install -q --no-build-isolation pyelas >/dev/null 2>&1 || echo "note: pyelas did not build; ELAS rows will say 'not available'"
	touch $(STAMP)

synth: $(STAMP)
	$(SD) synth --default

# the synthetic default is generated first only when it is the manifest in use
NEEDS_SYNTH := $(if $(MANIFEST),,synth)
DATASET_CMD = $(SD) dataset $(MANIFEST_OPT) --pairs $(PAIRS)

dataset: $(STAMP) $(NEEDS_SYNTH)
	$(DATASET_CMD)

# trains on the dataset that `siamdepth dataset` builds (or reuses) and prints as its last line
train: $(STAMP) $(NEEDS_SYNTH)
	set -o pipefail; d="$$($(DATASET_CMD) | tail -n 1)" && $(SD) train --dataset "$$d" --config $(CONFIG) $(TRAIN_OPT)

# one recording (VIDEO=file or manifest id) or every recording of MANIFEST (optionally SPLIT=test)
# VIDEO that is not a file is a recording id of MANIFEST
INFER_MANIFEST = $(if $(MANIFEST),--manifest $(MANIFEST),$(if $(wildcard $(VIDEO)),,--manifest data_manifests/synthetic.toml))
infer: $(STAMP)
	$(SD) infer $(if $(VIDEO),$(VIDEO) $(INFER_MANIFEST),--manifest $(or $(MANIFEST),data_manifests/synthetic.toml)) \
	  $(if $(RIGHT),--right $(RIGHT)) $(if $(LAYOUT),--layout $(LAYOUT)) $(if $(CALIB),--calib $(CALIB)) \
	  $(if $(RECTIFIED),--rectified) $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT)) $(if $(SPLIT),--split $(SPLIT)) \
	  $(ADAPT_OPT) $(REFINE_OPT) $(ENGINE_OPT)

eval: $(STAMP)
	$(SD) eval $(MANIFEST_OPT) --split test $(foreach c,$(CHECKPOINT),--checkpoint $(c)) $(ADAPT_OPT) \
	  $(ADAPT_SEEDS_OPT) $(REFINE_OPT)

# Table 2 over training seeds: one run per seed of each of SEEDS_CONFIGS (a Siamese one brings its Basic twin;
# trained or reused on the dataset `make dataset` builds with PAIRS), each evaluated; mean and std per method and
# test recording
SEEDS ?= 0,1,2
SEEDS_CONFIGS ?= cpu-match cpu-default
eval-seeds: $(STAMP) $(NEEDS_SYNTH)
	$(SD) eval-seeds $(MANIFEST_OPT) --split test --seeds $(SEEDS) $(foreach c,$(SEEDS_CONFIGS),--config $(c)) \
	  --pairs $(PAIRS) $(ADAPT_OPT) $(ADAPT_SEEDS_OPT) $(REFINE_OPT)

# the networks (CHECKPOINT, default the latest runs), each adapted to it, and the matchers on a real stereo clip
# unlike the training scenes (`siamdepth middlebury` writes it and prints its manifest; README "A real scene")
eval-middlebury: ADAPT = 1
eval-middlebury: $(STAMP)
	m="$$($(SD) middlebury)" && $(SD) eval --manifest "$${m##*$$'\n'}" --split test \
	  $(if $(CHECKPOINT),$(foreach c,$(CHECKPOINT),--checkpoint $(c)),--latest) \
	  $(ADAPT_OPT) $(ADAPT_SEEDS_OPT) $(REFINE_OPT)

# a stereo calibration from a checkerboard recording: VIDEO (+ LAYOUT, RIGHT) or LEFT + RIGHT image folders/globs;
# writes CALIB (default calib.yaml) with calibration_report.json and calibration_preview.png beside it
BOARD ?=
SQUARE ?=
LEFT ?=
calibrate: $(STAMP)
	$(SD) calibrate $(VIDEO) $(if $(LAYOUT),--layout $(LAYOUT)) $(if $(LEFT),--left '$(LEFT)') \
	  $(if $(RIGHT),--right '$(RIGHT)') $(if $(BOARD),--board $(BOARD)) $(if $(SQUARE),--square-mm $(SQUARE)) \
	  $(if $(CALIB),--out $(CALIB))

# the whole chain on the embedded synthetic default: synth, dataset, train Basic + Siamese, infer, eval
demo: $(STAMP)
	$(SD) demo --pairs $(PAIRS)

bench: $(STAMP)
	$(SD) bench ingest
	$(SD) bench train
	$(SD) bench infer
	$(SD) bench adapt
	$(SD) bench bulk

# the whole suite; CI adds --durations=15 (PYTEST_ARGS) to list the slowest tests
PYTEST_ARGS ?=
test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

# everything but the tests marked slow (subprocess, DDP, bench, end-to-end)
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check pipeline models tests
	$(BIN)/lint-imports

# the cache root siamdepth uses ($SIAMDEPTH_CACHE, else ./cache), through `siamdepth cache clear`: refused when it
# holds a file no stage wrote; without the environment only ./cache can go
clean:
	@echo "make clean: removing the cache root $(or $(SIAMDEPTH_CACHE),./cache) (trained networks, datasets, every cached stage) and ./outputs; data/ stays"
	$(if $(wildcard $(BIN)/siamdepth),$(BIN)/siamdepth cache clear,$(if $(SIAMDEPTH_CACHE),@echo "make clean: no environment to check $(SIAMDEPTH_CACHE) with: not removed",rm -rf cache))
	rm -rf outputs .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
