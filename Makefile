# Two entry points: `make demo` and `make test`. Both set up .venv first (idempotent).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU build of torch 2.13.0 lies on our machines' disk; elsewhere pip fetches it from the index.
# Override for a CUDA machine, e.g. `make setup TORCH_SPEC='torch==2.13.0'` with your index URL.
TORCH_SPEC ?= torch==2.13.0
DEMO_DIR ?= data/demo
# Two OpenBLAS threads fight open3d's pool on 2 cores (docs/design.md); one thread is as fast here.
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: setup test test-fast lint demo bench gpu-check gpu-cache clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet --disable-pip-version-check "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[prep,test]"
	@$(PY) -m tacocc_prep.check_env
	@touch $@

# `make test`: ruff, then every test. `make test-fast`: ruff, then the tests that need no synthetic world,
# cache or training run (pytest marker `slow`, registered in pyproject.toml).
test: setup lint
	$(PY) -m pytest -q tests

test-fast: setup lint
	$(PY) -m pytest -q -m "not slow" tests

# ruff over the whole tree (settings in pyproject.toml): the lint rules, and the formatting as `ruff format` leaves it.
lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

# The main job on the embedded default, end to end: a synthetic nuScenes world (summary and two pictures),
# the Parquet cache built from it through nuscenes-devkit exactly as from a real dataroot, a `tiny` training
# run long enough to learn (it prints where its time went), predictions on the two held-out scenes and the
# evaluation tables. One torch thread: two fight other jobs on a shared 2-core machine.
DEMO_STEPS ?= 150
DEMO_THREADS ?= 1
demo: setup
	$(VENV)/bin/tacocc-prep synth --out $(DEMO_DIR)/synth --scenes 10 --frames 12 --sweeps 4 --val-scenes 2 --seed 11 \
		--workers 2 --quiet
	$(PY) -m tacocc_prep.synth.nuscenes.summary $(DEMO_DIR)/synth
	$(PY) -m tacocc_prep.synth.nuscenes.figures $(DEMO_DIR)/synth --sample 8
	$(VENV)/bin/tacocc-prep nuscenes --dataroot $(DEMO_DIR)/synth/nuscenes --occ-root $(DEMO_DIR)/synth/occupancy \
		--out $(DEMO_DIR)/cache --workers 2
	rm -rf $(DEMO_DIR)/run $(DEMO_DIR)/pred
	$(VENV)/bin/tacocc-train --preset tiny --cache $(DEMO_DIR)/cache --out $(DEMO_DIR)/run --steps $(DEMO_STEPS) \
		--set threads=$(DEMO_THREADS) warmup_steps=10 log_every=10 checkpoint_every=50
	$(VENV)/bin/tacocc-predict --run $(DEMO_DIR)/run --cache $(DEMO_DIR)/cache --split val --out $(DEMO_DIR)/pred
	$(VENV)/bin/tacocc-eval --pred tiny=$(DEMO_DIR)/pred --cache $(DEMO_DIR)/cache --split val --ranges 25 50 100 \
		--out $(DEMO_DIR)/eval --format md json --figures

# The CUDA check (benchmarks/bench_gpu.py) on a GPU machine that has torch and the scientific stack but none
# of this project's set-up: no .venv, no prep extra, no network. It reads data/gpu_cache when it is there:
# build that here with `make gpu-cache` (31 MB, git-ignored) and carry it along.
GPU_PYTHON ?= python3
gpu-check:
	PYTHONPATH=. $(GPU_PYTHON) benchmarks/bench_gpu.py --out data/gpu_check

gpu-cache: setup
	$(VENV)/bin/tacocc-prep synth --out data/gpu_synth --scenes 2 --frames 2 --sweeps 9 --val-scenes 1 --image-size 1600x900 \
		--seed 5 --workers 2 --quiet
	$(VENV)/bin/tacocc-prep nuscenes --dataroot data/gpu_synth/nuscenes --occ-root data/gpu_synth/occupancy \
		--out data/gpu_cache --preset paper --workers 2 --quiet

bench: setup
	$(PY) benchmarks/bench_synth.py

clean:
	rm -rf $(VENV) $(DEMO_DIR) data/gpu_synth data/gpu_cache data/gpu_check .pytest_cache
