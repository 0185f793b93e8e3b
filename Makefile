# Two entry points for a new user (see README): `make run` and `make test`.
# Everything installs into .venv; a stamp file re-installs only when pyproject.toml changes.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python

.PHONY: run test setup setup-dev serve openapi bench clean dataset train evaluate ablation

run: setup
	PY=$(PY) bash scripts/main.sh

test: setup-dev
	PY=$(PY) bash scripts/test.sh

setup: $(VENV)/.stamp-all
setup-dev: $(VENV)/.stamp-dev

$(VENV)/.stamp-%: pyproject.toml
	bash scripts/system-deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[$*]"
	touch $@

# The dataset and the model (README "Rebuilding"); every one of them resumes when rerun.
# The training set of the shipped checkpoint, built in four steps into one folder: 150 random_urdfs + 150
# generated household shapes (each split 4:1), labeller v5 (physics-judged), 200 clutter scenes of them in
# the tray (what was datasets/mixed_v5); grown to 350 household shapes and 1,000 scenes; then 120 tins and
# 1,400 scenes; then 60 mugs and 1,800 scenes. A scene draws from the objects built so far, so fewer steps
# with the final counts would give other scenes. (Earlier training sets: mixed_v8 stops after the third
# step, DATA=datasets/mixed_v8 MUG_SCENES=0; mixed_v7 after the second, also TIN_SCENES=0; mixed_v6 after the
# second with GROWN_SCENES=600. Their scenes are v9's first.)
DATA ?= datasets/mixed_v9
OBJECTS ?= random_urdfs:150+household:150
SCENES ?= 200
GROWN_OBJECTS ?= random_urdfs:150+household:350
GROWN_SCENES ?= 1000
TIN_OBJECTS ?= $(GROWN_OBJECTS)+household:120:0:tin
TIN_SCENES ?= 1400
MUG_OBJECTS ?= $(TIN_OBJECTS)+household:60:0:mug
MUG_SCENES ?= 1800
# The shipped checkpoint is two 50-minute rounds on datasets/mixed_v9 from f61451e9 (its files are in git at
# 1ea5d3e:model/checkpoints/default): make train TRAIN_SEED=8 INIT=DIR_OF_F61451E9, then make train
# TRAIN_SEED=9 INIT=runs/mixed_seed8/last. A round starts from INIT (the shipped weights unless told
# otherwise); a further round takes another TRAIN_SEED (its own sample order and output folder).
TRAIN_MINUTES ?= 50
TRAIN_SEED ?= 9
TRAIN_LR ?= 2e-4
INIT ?= model/checkpoints/default
# The public held-out set's labels, AP only (never trained on): with a labelling budget 10 times the training
# set's, and physics judging the candidates the antipodal test leaves undecided too, since AP counts the labels'
# gaps as the detector's false positives (docs/dataset.md)
HELDOUT_DATA ?= datasets/heldout_v5_wide
HELDOUT_LABELS ?= --label-param target_good=3000 --label-param max_rounds=100 --label-param physics_good=500 \
	--label-param judge_undecided=true
BUILD := OMP_NUM_THREADS=1 $(PY) -m evaluator.world.build_dataset --out $(DATA) --split all --workers 2 --seed 0
dataset: setup
	$(BUILD) --objects $(OBJECTS) --scenes $(SCENES)
	$(BUILD) --objects $(GROWN_OBJECTS) --scenes $(GROWN_SCENES)
	test "$(TIN_SCENES)" = 0 || $(BUILD) --objects $(TIN_OBJECTS) --scenes $(TIN_SCENES)
	test "$(MUG_SCENES)" = 0 || $(BUILD) --objects $(MUG_OBJECTS) --scenes $(MUG_SCENES)
	OMP_NUM_THREADS=1 $(PY) -m evaluator.world.build_dataset --out $(HELDOUT_DATA) --objects heldout --split val \
		--workers 2 --seed 0 $(HELDOUT_LABELS)

# Fine-tunes the previous checkpoint on objects and scenes, with 1-2 fused views per cloud (the evaluator posts one).
train: setup-dev
	OMP_NUM_THREADS=1 $(VENV)/bin/torchrun --standalone --nproc_per_node 2 -m model.train --data $(DATA) --out runs/mixed_seed$(TRAIN_SEED) \
		--init $(INIT) --max-minutes $(TRAIN_MINUTES) --epochs 10000 --samples-per-epoch 512 --batch-size 8 \
		--lr $(TRAIN_LR) --views 2 --min-views 1 --val-max 40 --threads 1 --seed $(TRAIN_SEED)

# The card's AP tables: validation objects and scenes, then the public held-out set.
evaluate: setup-dev
	$(PY) -m model.evaluate --checkpoint model/checkpoints/default --data $(DATA) --write
	$(PY) -m model.evaluate --checkpoint model/checkpoints/default --data $(HELDOUT_DATA) --key heldout --write

ablation: setup-dev
	OMP_NUM_THREADS=1 $(PY) -m model.ablation --data $(DATA) --out runs/ablation --epochs 10 --samples-per-epoch 800 \
		--parallel 1 --card model/checkpoints/default

serve: setup
	$(PY) -m service

openapi: setup
	$(PY) -m service.openapi

bench: setup-dev
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
