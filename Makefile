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

# The main job on the embedded default: a synthetic nuScenes world (summary and two pictures), then the
# Parquet cache built from it through nuscenes-devkit, exactly as from a real dataroot.
demo: setup
	$(VENV)/bin/tacocc-prep synth --out $(DEMO_DIR) --scenes 2 --frames 6 --sweeps 9 --seed 0 --workers 2 --quiet
	$(PY) -m pipelines.synth.summary $(DEMO_DIR)
	$(PY) -m pipelines.synth.figures $(DEMO_DIR) --sample 8
	$(VENV)/bin/tacocc-prep nuscenes --dataroot $(DEMO_DIR)/nuscenes --occ-root $(DEMO_DIR)/occupancy \
		--out $(DEMO_DIR)/cache --workers 2

bench: setup
	$(PY) benchmarks/bench_synth.py

clean:
	rm -rf $(VENV) data/demo .pytest_cache
