# The two commands a user types on a fresh machine: `make demo` and `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DEB_PACKAGES := libegl1 libgl1 libgomp1 libusb-1.0-0 chromium chromium-driver
STAMP := $(VENV)/.installed
OUT ?= runs/demo
export DRAKE_ALLOW_NETWORK ?= meshcat

DATA ?= data/seen600
TRAIN_OUT ?= runs/train
WORKERS ?= 2

.PHONY: setup demo station-demo test lint clean system-packages weights ablation

setup: system-packages $(STAMP)

# Debian packages for headless EGL rendering (Drake's VTK), open3d and browser checks of replays.
system-packages:
	@missing=""; for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "Installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev,train]"
	@touch $(STAMP)

# The main job, short: one Cluttered scene of 5 novel objects with the shipped FlexLoG weights.
demo: setup
	$(PY) -m experiments.trials --out $(OUT) --settings cluttered --scenes 1 --objects 5 5 --split novel --overwrite

# The station alone: settle clutter, exercise the gripper and arm, render the camera.
station-demo: setup
	$(PY) -m station --out_dir runs/station_demo

test: setup
	$(PY) -m pytest -q -ra

# Regenerates the shipped weights from the repository alone (the measured steps add up to about 2 h on 2 cores:
# data 20 min, LoG 86 min, heatmap network 6 min; every step resumes when rerun).
weights: setup
	$(PY) -m flexlog.data --out $(DATA) --scenes 600 --shard_size 10 --workers $(WORKERS)
	$(PY) -m flexlog.train --data $(DATA) --out $(TRAIN_OUT) --config_file flexlog/weights/train.yaml
	cp $(TRAIN_OUT)/log.pt $(TRAIN_OUT)/heatmap.pt flexlog/weights/

# The model ablation (docs/benchmarks.md, "Model ablation"): four LoG encoders trained alike on a 200-scene set
# (2 epochs each), then scored with the shipped heatmap network on held-out scenes; about an hour on 2 cores, and
# every step resumes.
ABL_DATA ?= data/seen200
ABL_OUT ?= runs/abl
ABL_MODEL_default := {}
ABL_MODEL_pointnet := {encoder: pointnet}
ABL_MODEL_wider := {width: 64}
ABL_MODEL_deeper := {blocks: 2}
ablation: setup
	$(PY) -m flexlog.data --out $(ABL_DATA) --scenes 200 --shard_size 10 --workers $(WORKERS)
	$(foreach m,default pointnet wider deeper,$(PY) -m flexlog.train --data $(ABL_DATA) --out $(ABL_OUT)/$(m) \
	  --config_file flexlog/weights/train.yaml --what log \
	  --config_text "{log: {epochs: 2, shift_epochs: 1, anchor_sigma_deg: 0, model: $(ABL_MODEL_$(m))}}" &&) true
	$(PY) -m experiments.benchmark_detection --out $(ABL_OUT)/report --scenes 20 --detectors \
	  --ablation $(foreach m,default pointnet wider deeper,$(m)=$(ABL_OUT)/$(m)/log.pt)

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) runs .pytest_cache
