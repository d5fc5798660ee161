# rdjax: `make data train eval` runs the whole job on CONFIG (quick by default; CONFIG=paper
# for the paper's configuration).  Every target installs what it needs first (make setup).
CONFIG ?= quick
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
WORKDIR ?= runs/$(CONFIG)
export XLA_PYTHON_CLIENT_PREALLOCATE := false

.PHONY: setup test test-slow bench data train eval dagger finetune finetune-floor robustness all lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(STAMP)

test: setup
	$(BIN)/python -m pytest -q

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

bench: setup
	$(BIN)/python -m rdjax.bench

data: setup
	$(BIN)/python -m rdjax data --config $(CONFIG) --workdir $(WORKDIR)

train: setup
	$(BIN)/python -m rdjax train --config $(CONFIG) --loss mse --workdir $(WORKDIR)
	$(BIN)/python -m rdjax train --config $(CONFIG) --loss mod --workdir $(WORKDIR)
	$(BIN)/python -m rdjax train --config $(CONFIG) --loss mod --model deeponet --workdir $(WORKDIR)
	$(BIN)/python -m rdjax kernel-operator --config $(CONFIG) --workdir $(WORKDIR) --overwrite

eval: setup
	$(BIN)/python -m rdjax eval --config $(CONFIG) --workdir $(WORKDIR)

dagger: setup
	$(BIN)/python -m rdjax dagger --config $(CONFIG) --workdir $(WORKDIR) --overwrite

finetune: setup
	$(BIN)/python -m rdjax finetune --config $(CONFIG) --workdir $(WORKDIR) --overwrite

# issue #6's recipe: pretrained/paper-05ms-lti-lead fine-tuned in closed loop under a 7 s^-1
# decay floor (README, "Fine-tuning under a decay floor"); needs make data CONFIG=paper-05ms
FLOOR_OUT ?= runs/paper-05ms/models/deeponet-lti-floor-finetuned
finetune-floor: setup
	$(BIN)/python -m rdjax finetune --config paper-05ms --workdir runs/paper-05ms \
	  --from pretrained/paper-05ms-lti-lead --out $(FLOOR_OUT) --overwrite \
	  --n-val 32 --steps 1500 --batch 8 --T 2 --lr 3e-5 --imit log --w-sup 1 \
	  --single-mode 0.5 --val-single-mode 0.5 --tail-ref total --seed 21 \
	  --lti-min-rate 7 --tail-from 0.85 --w-tail 0.7

robustness: setup
	$(BIN)/python -m rdjax robustness --config $(CONFIG) --workdir $(WORKDIR)

all: data train eval

lint: setup
	$(BIN)/ruff check .

clean:
	rm -rf runs/quick runs/tiny
