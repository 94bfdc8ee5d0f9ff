# The two set-up commands of the README: `make demo` (the whole pipeline on local defaults) and
# `make test` (lint + tests). Both create .venv with a Python >= 3.12 found on this machine.
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_DIR ?= outputs/demo
DEMO_EPISODES ?= 8
DEMO_STEPS ?= 3000

# The first interpreter >= 3.12 among python3.13, python3.12, python3 and pyenv's installed versions.
PYTHON ?= $(shell for c in python3.13 python3.12 python3 $$(ls -d $$(pyenv root 2>/dev/null)/versions/3.1[2-9]*/bin/python 2>/dev/null); do \
	if command -v $$c >/dev/null 2>&1 && $$c -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then echo $$c; break; fi; done)

.PHONY: install system-deps demo test lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "error: no Python >= 3.12 found (lerobot 0.6 needs it); install one or pass PYTHON=..."; exit 1; }
	@$(MAKE) --no-print-directory system-deps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install -e ".[dev,viz]"
	@touch $(STAMP)

# FFmpeg's shared libraries let torchcodec decode video datasets (and silence its traceback on import).
# Installed with apt-get where that works; everything else runs without them.
system-deps:
	@if ldconfig -p 2>/dev/null | grep -q libavutil; then exit 0; fi; \
	if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg >/dev/null) \
		|| echo "note: could not install ffmpeg; torchcodec will print a traceback and LeRobot falls back to PyAV"; \
	else echo "note: install FFmpeg's shared libraries (Debian: apt-get install ffmpeg) for torchcodec"; fi

# The whole experiment on local defaults: record, prepare, train (LeRobot's trainer), evaluate, report.
# A longer run: make demo DEMO_DIR=outputs/long DEMO_EPISODES=30 DEMO_STEPS=12000
demo: $(STAMP)
	$(BIN)/caril-collect --output $(DEMO_DIR)/raw --episodes $(DEMO_EPISODES) --workers 2 --overwrite
	$(BIN)/caril-prepare --input $(DEMO_DIR)/raw --output $(DEMO_DIR)/prepared --overwrite
	rm -rf $(DEMO_DIR)/train
	$(BIN)/lerobot-train --config_path=configs/train_quickstart.json \
		--dataset.root=$(DEMO_DIR)/prepared/train --output_dir=$(DEMO_DIR)/train --steps=$(DEMO_STEPS)
	$(BIN)/caril-eval --train-dir $(DEMO_DIR)/train --output $(DEMO_DIR)/eval --overwrite
	@echo "report:  $(DEMO_DIR)/eval/report.md"
	@echo "results: $(DEMO_DIR)/eval/results.json"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/pytest -q

bench: $(STAMP)
	@for b in benchmarks/*_speed.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) outputs .pytest_cache .ruff_cache
