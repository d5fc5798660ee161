# rdjax: `make data train eval` runs the whole job on CONFIG (quick by default; CONFIG=paper
# for the paper's configuration).  Every target installs what it needs first (make setup).
CONFIG ?= quick
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
WORKDIR ?= runs/$(CONFIG)
export XLA_PYTHON_CLIENT_PREALLOCATE := false

.PHONY: setup test test-slow bench data train eval dagger finetune finetune-floor reproduce robustness all lint clean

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

# the fine-tuning stage of paper-05ms-lti-floor-finetuned, from the committed
# paper-05ms-lti-lead (needs make data CONFIG=paper-05ms); settings in the config file
FLOOR_OUT ?= runs/paper-05ms/models/deeponet-lti-floor-finetuned
finetune-floor: setup
	$(BIN)/python -m rdjax finetune --config experiments/configs/paper-05ms-floor-finetune.toml \
	  --workdir runs/paper-05ms --from paper-05ms-lti-lead --lti-min-rate 7 \
	  --out $(FLOOR_OUT) --overwrite

# rebuild a blessed model from nothing and compare it with its card (rdjax reproduce --list)
MODEL ?= paper-05ms-lti-floor-finetuned
reproduce: setup
	$(BIN)/python -m rdjax reproduce $(MODEL)

robustness: setup
	$(BIN)/python -m rdjax robustness --config $(CONFIG) --workdir $(WORKDIR)

all: data train eval

lint: setup
	$(BIN)/ruff check .

clean:
	rm -rf runs/quick runs/tiny
