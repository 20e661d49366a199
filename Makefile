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
SYNTH_ARGS ?= --tars 1 --segments-per-tar 2 --frames 199 --seed 0
PROTO_DIR := pipelines/waymo/protos

.PHONY: setup etl synth inspect test lint format proto bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $@

$(SYNTH)/.done: $(STAMP)
	$(BIN)/drivecast synth --out $(SYNTH) $(SYNTH_ARGS)
	@touch $@

synth: $(SYNTH)/.done

# Until the Beam ETL lands this generates the synthetic sample and inspects it.
etl: $(STAMP)
ifeq ($(strip $(INPUT)),)
	@$(MAKE) --no-print-directory synth
	$(BIN)/drivecast inspect '$(SYNTH)/*.tar' --limit 5
else
	$(BIN)/drivecast inspect '$(INPUT)' --limit 5
endif

test: $(STAMP)
	$(BIN)/python -m pytest -q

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

bench: $(STAMP)
	$(BIN)/python benchmarks/synth.py

clean:
	rm -rf $(DATA) .pytest_cache
