# Two entry points: `make demo` and `make test`. Both set up .venv first (idempotent).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU build of torch 2.13.0 lies on our machines' disk; elsewhere pip fetches it from the index.
# Override for a CUDA machine, e.g. `make setup TORCH_SPEC='torch==2.13.0'` with your index URL.
TORCH_SPEC ?= torch==2.13.0
DEMO_DIR ?= data/demo
# Two OpenBLAS threads fight open3d's pool on 2 cores (DESIGN.md); one thread is as fast here.
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: setup test demo bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet --disable-pip-version-check "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[prep,test]"
	@$(PY) -m pipelines.check_env
	@touch $@

test: setup
	$(PY) -m pytest -q tests

# The main job on the embedded default, end to end: a synthetic nuScenes world (summary and two pictures),
# the Parquet cache built from it through nuscenes-devkit exactly as from a real dataroot, a short `tiny`
# training run, predictions on the held-out scenes and the evaluation tables.
DEMO_STEPS ?= 60
demo: setup
	$(VENV)/bin/tacocc-prep synth --out $(DEMO_DIR)/synth --scenes 3 --frames 6 --sweeps 9 --seed 0 --workers 2 --quiet
	$(PY) -m pipelines.synth.summary $(DEMO_DIR)/synth
	$(PY) -m pipelines.synth.figures $(DEMO_DIR)/synth --sample 8
	$(VENV)/bin/tacocc-prep nuscenes --dataroot $(DEMO_DIR)/synth/nuscenes --occ-root $(DEMO_DIR)/synth/occupancy \
		--out $(DEMO_DIR)/cache --workers 2
	rm -rf $(DEMO_DIR)/run $(DEMO_DIR)/pred
	$(VENV)/bin/tacocc-train --config tiny --cache $(DEMO_DIR)/cache --out $(DEMO_DIR)/run --steps $(DEMO_STEPS) \
		--set threads=1 log_every=10 checkpoint_every=30
	$(VENV)/bin/tacocc-predict --run $(DEMO_DIR)/run --cache $(DEMO_DIR)/cache --split val --out $(DEMO_DIR)/pred
	$(VENV)/bin/tacocc-eval --pred tiny=$(DEMO_DIR)/pred --cache $(DEMO_DIR)/cache --split val --ranges 25 50 100 \
		--out $(DEMO_DIR)/eval --format md json --figures

bench: setup
	$(PY) benchmarks/bench_synth.py

clean:
	rm -rf $(VENV) $(DEMO_DIR) .pytest_cache
