# drivecast: every target sets up its own environment first (.venv/, reinstalled only when
# pyproject.toml changes), so a newcomer's `make etl` and `make test` work on a fresh machine.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DATA ?= data
SYNTH ?= $(DATA)/synthetic
STORE ?= $(DATA)/store
# Real data: make etl INPUT='path/to/*.tar'. Empty means the synthetic sample.
INPUT ?=
SYNTH_ARGS ?= --tars 2 --segments-per-tar 2 --frames 199 --seed 0
PROTO_DIR := pipelines/waymo/protos

.PHONY: setup etl synth train train-large simulate-large train-camera retrain serve sql test test-fast lint format proto bench bench-etl \
	bench-sql clean cluster cluster-down

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $@

$(SYNTH)/.done: | $(STAMP)
	$(BIN)/drivecast synth --out $(SYNTH) $(SYNTH_ARGS)
	@touch $@

synth: $(SYNTH)/.done

# The main job. No INPUT: the synthetic sample (generated once), embedded with seeded RANDOM
# resnet18 weights since these machines cannot download pretrained ones. Real data:
#   make etl INPUT='/data/waymo/*.tar' ETL_ARGS='--weights imagenet --embedding-model resnet152'
ETL_ARGS ?= --cameras all --embedding-model resnet18 --weights random
etl: $(STAMP)
ifeq ($(strip $(INPUT)),)
	@$(MAKE) --no-print-directory synth
	$(BIN)/drivecast etl --input '$(SYNTH)/*.tar' --store $(STORE) $(ETL_ARGS)
else
	$(BIN)/drivecast etl --input $(INPUT) --store $(STORE) $(ETL_ARGS)
endif

# Trains every model of the paper's table, the trivial baselines (persist, zero) and the IDM
# reference on the store that `make etl` builds, then writes data/reports/ for that store's
# models. TRAIN_ARGS='--quick' for a smoke run (the report then says QUICK on every such row).
TRAIN_ARGS ?=
# The paper's form (absolute targets, MSE) keeps `make train` at its time; TRAIN_FORM= lets each
# learned model choose target form and loss on validation (six fits each: docs/training.md).
TRAIN_FORM ?= --target absolute --loss mse
train: etl
	$(BIN)/drivecast train --store $(STORE) --model all --threads 2 $(TRAIN_FORM) $(TRAIN_ARGS)
	$(BIN)/drivecast report --store $(STORE)

# The documented larger world of docs/EXPERIMENTS.md (204 segments, 102 for training, numbers
# only): synthesised and ETL'd once, then every numeric model trained choosing its form and
# settings on validation, and reported (the README's results table). Two trainers run side by
# side on one thread each (the machine has 2 cores): lstm_12, whose search is the longest, and
# the other models; the dataset is built first so that they share it.
LARGE ?= $(DATA)/large
LARGE_SYNTH_ARGS ?= --tars 17 --segments-per-tar 6 --frames 199 --seed 2204 --cameras FRONT \
	--image-width 160
LARGE_MODELS_1 ?= lstm_12
LARGE_MODELS_2 ?= persist,zero,idm,lightgbm,nn,stacked
$(LARGE)/synthetic/.done: | $(STAMP)
	$(BIN)/drivecast synth --out $(LARGE)/synthetic $(LARGE_SYNTH_ARGS) --workers 2
	@touch $@

train-large: $(LARGE)/synthetic/.done
	$(BIN)/drivecast etl --input '$(LARGE)/synthetic/*.tar' --store $(LARGE)/store --cameras none \
		--no-previews
	$(BIN)/drivecast dataset build --store $(LARGE)/store
	$(BIN)/drivecast train --store $(LARGE)/store --models $(LARGE)/models \
		--model $(LARGE_MODELS_1) --threads 1 $(TRAIN_ARGS) & first=$$!; \
	$(BIN)/drivecast train --store $(LARGE)/store --models $(LARGE)/models \
		--model $(LARGE_MODELS_2) --threads 1 $(TRAIN_ARGS); rc=$$?; \
	wait $$first && exit $$rc
	$(BIN)/drivecast report --store $(LARGE)/store --models $(LARGE)/models --out $(LARGE)/reports

# Issue 23's larger world in closed loop (docs/simulation.md#the-larger-world), after
# train-large: the IDM calibrated on the training events' replays beside lstm_12 fine-tuned
# through them (once each: the stamp; each registers a new version), then the test events'
# replays of every model, the newest versions beside v0001, train-large's. SIMULATE_ARGS='--no-store' leaves the store's rollouts as they are.
SIMULATE_ARGS ?=
$(LARGE)/models/.closed-loop: | $(STAMP)
	$(BIN)/drivecast simulate --calibrate-idm --model idm:v0001 --store $(LARGE)/store \
		--models $(LARGE)/models & first=$$!; \
	$(BIN)/drivecast finetune --model lstm_12:v0001 --store $(LARGE)/store \
		--models $(LARGE)/models --threads 1; rc=$$?; \
	wait $$first && exit $$rc
	@touch $@

simulate-large: $(LARGE)/models/.closed-loop
	$(BIN)/drivecast simulate --model lstm_12 --model lstm_12:v0001 --model idm \
		--model idm:v0001 --model nn --model lightgbm --model persist --model zero \
		--store $(LARGE)/store --models $(LARGE)/models --simulations $(LARGE)/simulations \
		$(SIMULATE_ARGS)

# Issue 25's camera world (docs/EXPERIMENTS.md#a-store-trained-encoder-on-the-crops-issue-25-2026-12-24-later):
# 216 segments (108 train and validation, 108 test) with FRONT at 480 px, the regions of
# interest cut at full resolution and embedded with the seeded random ResNet18 (whole images
# at 224 px, crops at their own size); then lstm_front-roi beside lstm_12 (with persist and
# zero) and lstm_front-roienc (the store-trained crop encoder, trained first), one thread each,
# each choosing its loss and settings (the region models' camera-channel dropout) on validation
# with the residual target, and the report. Seed 2704: the worlds of seeds 2504 and 2604 (108
# segments each) had their tests read.
CAMERA ?= $(DATA)/camera
CAMERA_SYNTH_ARGS ?= --tars 18 --segments-per-tar 6 --frames 80 --seed 2704 --cameras FRONT
CAMERA_TRAIN_ARGS ?= --target residual --loss search
$(CAMERA)/synthetic/.done: | $(STAMP)
	$(BIN)/drivecast synth --out $(CAMERA)/synthetic $(CAMERA_SYNTH_ARGS) --workers 2
	@touch $@

train-camera: $(CAMERA)/synthetic/.done
	$(BIN)/drivecast etl --input '$(CAMERA)/synthetic/*.tar' --store $(CAMERA)/store \
		--cameras FRONT --embedding-model resnet18 --weights random \
		--regions lead,ahead,next_left,next_right
	$(BIN)/drivecast dataset build --store $(CAMERA)/store
	$(BIN)/drivecast train --store $(CAMERA)/store --models $(CAMERA)/models \
		--model lstm_front-roi --threads 1 $(CAMERA_TRAIN_ARGS) $(TRAIN_ARGS) & first=$$!; \
	$(BIN)/drivecast train --store $(CAMERA)/store --models $(CAMERA)/models \
		--model persist,zero,lstm_12,lstm_front-roienc --threads 1 $(CAMERA_TRAIN_ARGS) \
		$(TRAIN_ARGS); rc=$$?; \
	wait $$first && exit $$rc
	$(BIN)/drivecast report --store $(CAMERA)/store --models $(CAMERA)/models \
		--out $(CAMERA)/reports

# One retraining cycle (docs/retraining.md) on the store `make etl` builds, with that ETL's
# settings: the ETL of new tars, challengers, the gate, promotion; nothing new is a skip in
# seconds. RETRAIN_ARGS='--quick' for a smoke run.
RETRAIN_ARGS ?=
RETRAIN_INPUT = $(if $(strip $(INPUT)),$(INPUT),'$(SYNTH)/*.tar')
retrain: etl
	$(BIN)/drivecast retrain --input $(RETRAIN_INPUT) --store $(STORE) --models $(DATA)/models $(RETRAIN_ARGS)

# Serves the registry's champion over HTTP (SERVE_ARGS='--model lstm_12' serves one by name).
# A registry with no champion yet (none marked in `models list`) gets CHAMPION's newest version
# promoted first; an existing champion (e.g. one retraining promoted) is kept.
MODELS ?= $(DATA)/models
CHAMPION ?= lstm_12
SERVE_ARGS ?=
serve: $(STAMP)
	@$(BIN)/drivecast models list --models $(MODELS) | grep -qw champion \
		|| $(BIN)/drivecast models promote $(CHAMPION) --models $(MODELS)
	$(BIN)/drivecast serve --store $(STORE) --models $(MODELS) $(SERVE_ARGS)

# An SQL session over the store: history, multi-line statements, .tables, .schema, .mode,
# .maxrows; nothing it runs may write into the store.
sql: $(STAMP)
	$(BIN)/drivecast sql --store $(STORE)

# A local dask.distributed cluster (a scheduler and WORKERS worker processes of this venv) that
# stays up; its address is printed and kept in $(CLUSTER_DIR)/cluster.json, logs beside it.
# Then: drivecast etl --input ... --store ... --runner dask --dask-address <that address>
#   make etl ETL_ARGS="--runner dask --dask-address $$(make -s cluster)"
WORKERS ?= 2
CLUSTER_DIR ?= $(DATA)/cluster
cluster: $(STAMP)
	@$(BIN)/python -m pipelines.dask_cluster up --dir $(CLUSTER_DIR) --workers $(WORKERS)

cluster-down: $(STAMP)
	@$(BIN)/python -m pipelines.dask_cluster down --dir $(CLUSTER_DIR)

# Both test targets run in TEST_WORKERS processes (pytest-xdist; auto: one per CPU core, 0 runs in
# this process). --dist loadfile keeps each module's tests in one worker, so a module's
# fixtures are built once; the tests use free ports and their own tmp folders.
TEST_WORKERS ?= auto
PYTEST_WORKERS = -n $(TEST_WORKERS) --dist loadfile

# The whole suite (the slow tests run the ETL, train models, start servers and browsers).
test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_WORKERS)

# Everything but the tests marked slow, for the edit-test loop (under a minute on 2 cores).
# Modules marked slow as a whole are not even imported (tests/conftest.py). No fast test uses
# the schemathesis, hypothesis or anyio pytest plugins; not loading them saves their import
# and pytest's assertion rewriting of their ~250 modules.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_WORKERS) -m "not slow" \
		-p no:schemathesis -p no:hypothesispytest -p no:anyio

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# Regenerates the checked-in Python module of the proto subset; a test fails when it is stale.
proto: $(STAMP)
	$(BIN)/python -m grpc_tools.protoc -I $(PROTO_DIR) --python_out=$(PROTO_DIR) \
		--pyi_out=$(PROTO_DIR) $(PROTO_DIR)/drivecast_waymo.proto

# Benchmarks print a figure and its ratio to a baseline measured in the same run
# (benchmarks/README.md). BENCH_ARGS=--quick for a smoke run of the ETL ones.
BENCH_ARGS ?=
bench: bench-etl bench-sql
	$(BIN)/python benchmarks/reader.py
	$(BIN)/python benchmarks/synth.py
	$(BIN)/python benchmarks/render.py
	$(BIN)/python benchmarks/detection.py
	$(BIN)/python benchmarks/dataset_build.py

bench-etl: $(STAMP)
	$(BIN)/python benchmarks/etl.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/rerun.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/etl_memory.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/embed_stage.py $(BENCH_ARGS)

# One query through `drivecast sql` against bare DuckDB, on the store `make etl` builds.
bench-sql: etl
	$(BIN)/python benchmarks/sql.py --store $(STORE)

clean:
	rm -rf $(DATA) .pytest_cache
