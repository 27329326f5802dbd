# The two commands a user types on a fresh machine: `make demo` and `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DEB_PACKAGES := libegl1 libgl1 libgomp1 libusb-1.0-0 chromium chromium-driver
STAMP := $(VENV)/.installed
OUT ?= runs/demo
export DRAKE_ALLOW_NETWORK ?= meshcat

DATA ?= data/corpus600
TRAIN_OUT ?= runs/train
WORKERS ?= 2

.PHONY: setup demo station-demo test lint clean system-packages weights ablation soak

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
	$(PY) -m flexlog.prepare
	@touch $(STAMP)

# The main job, short: one Cluttered scene of 5 novel objects with the shipped FlexLoG weights.
demo: setup
	$(PY) -m experiments.trials --out $(OUT) --settings cluttered --scenes 1 --objects 5 5 --split novel --overwrite

# The station alone: settle clutter, exercise the gripper and arm, render the camera.
station-demo: setup
	$(PY) -m station --out_dir runs/station_demo

test: setup
	$(PY) -m pytest -q -ra

# Regenerates the shipped weights from the repository alone (docs/training.md has the measured time; every step
# resumes when rerun).
weights: setup
	$(PY) -m flexlog.data --out $(DATA) --config_file flexlog/weights/data.yaml --workers $(WORKERS)
	$(PY) -m flexlog.train --data $(DATA) --out $(TRAIN_OUT) --config_file flexlog/weights/train.yaml --what all
	cp $(TRAIN_OUT)/log.pt $(TRAIN_OUT)/heatmap.pt $(TRAIN_OUT)/graspness.pt flexlog/weights/

# The model ablation and AP against corpus size (docs/benchmarks.md, "Model ablation"): four LoG encoders trained
# alike on the first 200 scenes of the shipped weights' data, and the default encoder on 200 scenes drawn from
# smaller nested subsets of the corpus (2 epochs each), all scored in one benchmark run with the shipped heatmap
# network; every step resumes.
ABL_DATA ?= data/corpus200
ABL_OUT ?= runs/abl
ABL_SIZES ?= 50 200
ABL_MODEL_default := {}
ABL_MODEL_pointnet := {encoder: pointnet}
ABL_MODEL_wider := {width: 64}
ABL_MODEL_deeper := {blocks: 2}
ABL_TRAIN := --config_file flexlog/weights/train.yaml --what log \
  --config_text "{log: {epochs: 2, shift_epochs: 1, anchor_sigma_deg: 0
ablation: setup
	$(PY) -m flexlog.data --out $(ABL_DATA) --config_file flexlog/weights/data.yaml --scenes 200 --workers $(WORKERS)
	$(foreach n,$(ABL_SIZES),$(PY) -m flexlog.data --out $(ABL_DATA)_shapes$(n) --config_file flexlog/weights/data.yaml \
	  --scenes 200 --config_text "{corpus_shapes: $(n)}" --workers $(WORKERS) &&) true
	$(foreach m,default pointnet wider deeper,$(PY) -m flexlog.train --data $(ABL_DATA) --out $(ABL_OUT)/$(m) \
	  $(ABL_TRAIN), model: $(ABL_MODEL_$(m))}}" &&) true
	$(foreach n,$(ABL_SIZES),$(PY) -m flexlog.train --data $(ABL_DATA)_shapes$(n) --out $(ABL_OUT)/shapes$(n) \
	  $(ABL_TRAIN)}}" &&) true
	$(PY) -m experiments.benchmark_detection --out $(ABL_OUT)/report --scenes 20 --detectors antipodal --resume \
	  --ablation $(foreach m,default pointnet wider deeper,$(m)=$(ABL_OUT)/$(m)/log.pt) \
	  $(foreach n,$(ABL_SIZES),shapes$(n)=$(ABL_OUT)/shapes$(n)/log.pt)
	$(PY) -m experiments.corpus_size --report $(ABL_OUT)/report/report.json --out $(ABL_OUT)/report/ap_vs_corpus_size.png \
	  $(foreach n,$(ABL_SIZES),shapes$(n)=$(n)) default=all

# The soak (docs/testing.md, "Soak"): >= 300 first picks over every split, setting and a folder of user meshes,
# one trials process per run; resumes.
soak: setup
	DRAKE_ALLOW_NETWORK=none $(PY) -m experiments.soak --out runs/soak

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) runs .pytest_cache
