# The two set-up commands of the README: `make demo` (the whole pipeline on local defaults) and
# `make test` (lint + tests). Both create .venv with a Python >= 3.12 found on this machine.
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_DIR ?= outputs/demo
DEMO_EPISODES ?= 64
DEMO_STEPS ?= 1500
DEMO_RUNS ?= 3
DEMO_SCENARIOS ?= 20
DEMO_CHECKPOINTS ?= last
DEMO_ARMS ?= caril,regression,classification_only,expert,caril_improved,oracle_gate
# The improved correction (arm caril_improved) is the candidate rule that departs least on the tune stream: DEMO_TUNE_ARMS
# drive DEMO_TUNE_SCENARIOS tune scenarios per condition (DEMO_CONDITIONS but the paper's fixed routes) first.
DEMO_TUNE_ARMS ?= caril_disagreement,caril_blend,caril_learned_gate
DEMO_TUNE_SCENARIOS ?= 10
# Conditions: named ones and shift axes (every level of the axis, level 0 = nominal), docs/evaluation.md.
DEMO_CONDITIONS ?= curvature,disturbed,held_out,paper
# Hand-over: 4 of caril-eval's 8 default target rates (each rate is ~0.5-1 min of the demo's evaluation);
# make experiment sweeps all 8 (docs/uncertainty-and-handover.md).
DEMO_HANDOVER ?= --handover-scores one_minus_max_p,mc_std,ensemble_std --handover-rates 0.005,0.02,0.05,0.2
DEMO_REGRESSION_ONLY ?= 0
DEMO_POINTS ?= 100
DEMO_WORKERS ?= 2
# Where caril-collect, caril-eval and caril-dagger run their jobs, e.g. "--executor ray --ray-address auto" (docs/ray.md).
DEMO_EXECUTOR ?=
# make dagger: data aggregation from the demo's training runs, deployed on DAGGER_TARGET (docs/data-aggregation.md).
# warm_start: from_scratch retrains 1500 steps per round (~80 s alone, ~5 min under load), too slow for 30 rounds.
DAGGER_STRATEGIES ?= bc,dagger,hg_dagger:one_minus_max_p,confidence:one_minus_max_p,random
DAGGER_TARGET ?= held_out
DAGGER_TRAINING ?= warm_start
DAGGER_ROUNDS ?= 2
DAGGER_LABELS ?= 500
# Each round's labels join the aggregate this many times (their weight in lerobot-train's uniform sampling).
DAGGER_LABEL_COPIES ?= 1
DAGGER_ROADS ?= 8
# Training steps per round; empty: the training mode's rule (from_scratch: the base run's; warm_start: 2 passes).
DAGGER_STEPS ?=
RUN_SEEDS = $(shell seq 1 $(DEMO_RUNS))
comma := ,
TUNE_CONDITIONS = $(subst $() ,$(comma),$(filter-out paper,$(subst $(comma), ,$(DEMO_CONDITIONS))))
TRAIN_DIRS = $(foreach run,$(RUN_SEEDS),--train-dir $(DEMO_DIR)/train/seed_$(run))
# With DEMO_REGRESSION_ONLY=1: a second training configuration (classification loss weight 0) per seed.
# With ACT_STEPS > 0: LeRobot's ACT (configs/train_act.json) trained per seed for ACT_STEPS steps, the arm "act";
# its training seconds go to timing.json as "train_act" (inside "train").
ACT_STEPS ?= 0
ACT_EVAL = $(if $(filter-out 0,$(ACT_STEPS)),$(foreach run,$(RUN_SEEDS),--policy act=$(DEMO_DIR)/train_act/seed_$(run)))
REGRESSION_ONLY_EVAL = $(if $(filter 1,$(DEMO_REGRESSION_ONLY)),$(foreach run,$(RUN_SEEDS),--regression-only-dir \
	$(DEMO_DIR)/train_regression_only/seed_$(run)))

# The first interpreter >= 3.12 among python3.13, python3.12, python3 and pyenv's installed versions.
PYTHON ?= $(shell for c in python3.13 python3.12 python3 $$(ls -d $$(pyenv root 2>/dev/null)/versions/3.1[2-9]*/bin/python 2>/dev/null); do \
	if command -v $$c >/dev/null 2>&1 && $$c -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then echo $$c; break; fi; done)

.PHONY: install system-deps demo dagger experiment experiment-dagger readme test lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "error: no Python >= 3.12 found (lerobot 0.6 needs it); install one or pass PYTHON=..."; exit 1; }
	@start=$$(date +%s); \
	$(MAKE) --no-print-directory system-deps && \
	$(PYTHON) -m venv $(VENV) && \
	$(BIN)/python -m pip install --upgrade pip && \
	$(BIN)/python -m pip install -e ".[dev,viz,ray]" && \
	echo $$(( $$(date +%s) - start )) > $(STAMP)  # the install's seconds, for the demo's timing.json

# FFmpeg's shared libraries let torchcodec decode video datasets (and silence its traceback on import).
# Installed with apt-get where that works; everything else runs without them.
system-deps:
	@if ldconfig -p 2>/dev/null | grep -q libavutil; then exit 0; fi; \
	if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg >/dev/null) \
		|| echo "note: could not install ffmpeg; torchcodec will print a traceback and LeRobot falls back to PyAV"; \
	else echo "note: install FFmpeg's shared libraries (Debian: apt-get install ffmpeg) for torchcodec"; fi

# The whole experiment on local defaults: record random roads, prepare, train DEMO_RUNS seeds (LeRobot's
# trainer), choose the improved correction on the tune stream, evaluate every arm on DEMO_SCENARIOS scenarios per
# condition, report. Stage times go to
# $(DEMO_DIR)/timing.json. The bigger version: make experiment. The steering range is fixed at 30 deg (the
# automatic choice for the training roads is 20 deg, too little for the held-out roads' 14 m curves).
demo: $(STAMP)
	@mkdir -p $(DEMO_DIR); t0=$$(date +%s); \
	$(BIN)/caril-collect --output $(DEMO_DIR)/raw --scenarios train --episodes $(DEMO_EPISODES) --steering-range 30 \
		--workers 2 --overwrite $(DEMO_EXECUTOR) \
	&& $(BIN)/caril-collect --output $(DEMO_DIR)/val --scenarios train --seed 1 --episodes 16 --steering-range 30 \
		--workers 2 --overwrite $(DEMO_EXECUTOR) \
	&& $(BIN)/caril-collect --output $(DEMO_DIR)/shifted_held_out --scenarios held_out --seed 2 --episodes 16 \
		--steering-range 30 --workers 2 --overwrite $(DEMO_EXECUTOR) \
	&& $(BIN)/caril-collect --output $(DEMO_DIR)/shifted_dusk --scenarios train --palette dusk --seed 3 --episodes 16 \
		--steering-range 30 --workers 2 --overwrite $(DEMO_EXECUTOR) \
	&& t1=$$(date +%s) \
	&& $(BIN)/caril-prepare --input $(DEMO_DIR)/raw --output $(DEMO_DIR)/prepared --train-towns '' --split-towns train \
		--overwrite \
	&& t2=$$(date +%s) && act=0 && rm -rf $(DEMO_DIR)/train $(DEMO_DIR)/train_regression_only $(DEMO_DIR)/train_act \
	&& for run in $(RUN_SEEDS); do \
		$(BIN)/lerobot-train --config_path=configs/train_quickstart.json --dataset.root=$(DEMO_DIR)/prepared/train \
			--output_dir=$(DEMO_DIR)/train/seed_$$run --steps=$(DEMO_STEPS) --seed=$$run || exit 1; \
		if [ "$(DEMO_REGRESSION_ONLY)" = 1 ]; then \
			$(BIN)/lerobot-train --config_path=configs/train_quickstart.json \
				--dataset.root=$(DEMO_DIR)/prepared/train --policy.classification_loss_weight=0 \
				--output_dir=$(DEMO_DIR)/train_regression_only/seed_$$run --steps=$(DEMO_STEPS) --seed=$$run || exit 1; \
		fi; \
		if [ "$(ACT_STEPS)" != 0 ]; then \
			a0=$$(date +%s); OMP_NUM_THREADS=1 $(BIN)/lerobot-train --config_path=configs/train_act.json \
				--dataset.root=$(DEMO_DIR)/prepared/train --output_dir=$(DEMO_DIR)/train_act/seed_$$run \
				--steps=$(ACT_STEPS) --seed=$$run || exit 1; act=$$((act + $$(date +%s) - a0)); \
		fi; \
	done \
	&& t3=$$(date +%s) \
	&& $(BIN)/caril-eval $(TRAIN_DIRS) --val-dataset $(DEMO_DIR)/val --scenario-stream tune --arms $(DEMO_TUNE_ARMS) \
		--conditions $(TUNE_CONDITIONS) --scenarios $(DEMO_TUNE_SCENARIOS) --checkpoints $(DEMO_CHECKPOINTS) \
		--n-points $(DEMO_POINTS) --workers $(DEMO_WORKERS) --output $(DEMO_DIR)/tune --overwrite $(DEMO_EXECUTOR) \
	&& t4=$$(date +%s) \
	&& $(BIN)/caril-eval $(TRAIN_DIRS) --improved-correction $(DEMO_DIR)/tune/results.json \
		--val-dataset $(DEMO_DIR)/val --offline-set held_out=$(DEMO_DIR)/shifted_held_out \
		--offline-set dusk=$(DEMO_DIR)/shifted_dusk --arms $(DEMO_ARMS) $(DEMO_HANDOVER) $(REGRESSION_ONLY_EVAL) $(ACT_EVAL) \
		--conditions $(DEMO_CONDITIONS) --scenarios $(DEMO_SCENARIOS) --checkpoints $(DEMO_CHECKPOINTS) \
		--n-points $(DEMO_POINTS) \
		--workers $(DEMO_WORKERS) --output $(DEMO_DIR)/eval --overwrite $(DEMO_EXECUTOR) \
	&& t5=$$(date +%s) \
	&& printf '{"install": %s, "collect": %s, "prepare": %s, "train": %s, "train_act": %s, "tune": %s, "evaluate": %s, "total": %s}\n' \
		"$$(grep -hs . $(STAMP) || echo null)" $$((t1-t0)) $$((t2-t1)) $$((t3-t2)) $$act $$((t4-t3)) $$((t5-t4)) $$((t5-t0)) \
		> $(DEMO_DIR)/timing.json
	@echo "report:  $(DEMO_DIR)/eval/report.md"
	@echo "results: $(DEMO_DIR)/eval/results.json"

# Data aggregation on the target roads: bc, DAgger, HG-DAgger, confidence-chosen and random labels at equal
# expert labels, from every training run of $(DEMO_DIR) (run make demo first), evaluated on DEMO_SCENARIOS of
# the target's evaluation scenarios each.
dagger: $(STAMP)
	$(BIN)/caril-dagger $(foreach run,$(RUN_SEEDS),--checkpoint $(DEMO_DIR)/train/seed_$(run)) \
		--dataset $(DEMO_DIR)/prepared/train \
		--val-dataset $(DEMO_DIR)/val --output $(DEMO_DIR)/dagger --strategies $(DAGGER_STRATEGIES) \
		--target $(DAGGER_TARGET) --training $(DAGGER_TRAINING) \
		--rounds $(DAGGER_ROUNDS) --labels-per-round $(DAGGER_LABELS) \
		--label-copies $(DAGGER_LABEL_COPIES) --scenarios-per-round $(DAGGER_ROADS) \
		$(if $(DAGGER_STEPS),--steps-per-round $(DAGGER_STEPS)) --eval-scenarios $(DEMO_SCENARIOS) --overwrite \
		$(DEMO_EXECUTOR)

# The bigger experiment: 5 runs, every shift axis with 50 scenarios per level (31 conditions), the arms of the
# primary comparisons (caril, regression, classification_only, caril_improved), the expert (the ceiling) and the
# oracle gate (the room a gate has): README, its experiment block, for the wall time on 2 cores;
# benchmarks/README.md, "What make experiment costs". Each extra arm adds ~14 min there, the hand-over sweep
# ~10 min a score. Opt in with EXPERIMENT_ARMS=$(EXPERIMENT_ARMS),... (the secondary arms: caril_disagreement, caril_blend,
# caril_learned_gate, caril_expected, caril_calibrated, mc_dropout, ensemble), EXPERIMENT_HANDOVER="--handover-scores
# one_minus_max_p,disagreement" (all 8 rates) and EXPERIMENT_ACT_STEPS=300 (LeRobot's ACT, 5 runs: ~25 min of
# training and an estimated 45-70 min of driving, over the 2 h: its ResNet-18 costs ~5.7 ms an image on one
# thread, pilotnet ~0.36 ms).
EXPERIMENT_CONDITIONS ?= curvature,lane_width,disturbance,lighting,blur,noise,occlusion,held_out,paper
EXPERIMENT_ARMS ?= caril,regression,classification_only,caril_improved,expert,oracle_gate
EXPERIMENT_ACT_STEPS ?= 0
EXPERIMENT_HANDOVER ?=
experiment:
	$(MAKE) demo DEMO_DIR=outputs/experiment DEMO_EPISODES=200 DEMO_STEPS=2000 DEMO_RUNS=5 DEMO_SCENARIOS=50 \
		DEMO_TUNE_SCENARIOS=5 DEMO_CONDITIONS=$(EXPERIMENT_CONDITIONS) DEMO_ARMS=$(EXPERIMENT_ARMS) \
		ACT_STEPS=$(EXPERIMENT_ACT_STEPS) DEMO_HANDOVER="$(EXPERIMENT_HANDOVER)"

# Its data aggregation comparison, from all 5 runs of make experiment (it needs their training stage only):
# make dagger's strategies, rounds and training on 50 evaluation scenarios of the target per run: 113 min alone on
# 2 cores (README, its data aggregation block), measured before the frame cache served the rounds' datasets
# (their training read every frame through LeRobot's reader, ~2x slower).
experiment-dagger:
	$(MAKE) dagger DEMO_DIR=outputs/experiment DEMO_RUNS=5 DEMO_SCENARIOS=50

# Regenerate the README's headline results and docs/results/ from the demo's and the experiment's outputs
# (copied into their committed records docs/results/<run>/), or from those records alone.
readme: $(STAMP)
	$(BIN)/python -m caril_policy.evaluation.reporting.readme --readme README.md \
		$(foreach run,demo experiment,$(if $(wildcard outputs/$(run)/eval/results.json),--run $(run)=outputs/$(run)))

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The suite in TEST_WORKERS processes (pytest-xdist), each test module whole in one of them (its fixtures built once).
TEST_WORKERS ?= 2
test: lint
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP)
	@for b in benchmarks/*_speed.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) outputs .pytest_cache .ruff_cache
