# stitch_jax — make targets. `make demo` and `make test` are all a fresh machine needs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.install.stamp
CONFIG ?= denoisers/tiny.json
RUN_DIR ?= runs/$(basename $(notdir $(CONFIG)))
TASK ?= pendulum
export PYTHONUNBUFFERED := 1

.PHONY: help install test demo eval train suite toy-figures benchmark perf clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-12s %s\n", $$1, $$2}'

install: $(STAMP)  ## create .venv and install the package with its dev extra (idempotent)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: install  ## run the CPU test suite
	JAX_PLATFORMS=cpu $(PY) -m pytest -q -n 2 --dist loadgroup

demo: install  ## STITCH-OPE and every baseline on the CPU pendulum suite: prints the table, figures in runs/demo
	JAX_PLATFORMS=cpu $(PY) -m stitch_jax demo

eval: install  ## evaluate estimators on a suite: make eval TASK=<name> [ESTIMATORS=a,b] [TRIALS=K] [RESUME=1] [SET="k=v ..."]
	$(PY) -m stitch_jax evaluate --task $(TASK) $(if $(ESTIMATORS),--estimators $(ESTIMATORS)) \
		$(if $(TRIALS),--trials $(TRIALS)) $(if $(RESUME),--resume) $(foreach kv,$(SET),--set $(kv))

train: install  ## train a trajectory diffusion model: make train CONFIG=denoisers/<name>.json (shipped) or a file
	$(PY) -m stitch_jax train --config $(CONFIG) --run-dir $(RUN_DIR)

suite: install  ## build a benchmark suite: make suite TASK=<name> (GPU for the MJX tasks)
	$(PY) -m stitch_jax suite --task $(TASK)

toy-figures: install  ## write experiments/results/toy_stitching.png and toy_negative_guidance.png
	JAX_PLATFORMS=cpu $(PY) -m stitch_jax toy-figures --out-dir experiments/results

benchmark: install  ## GPU: the full protocol on a suite (curve, eval, ablations, consistency on hopper): make benchmark TASK=hopper
	$(PY) experiments/bench/benchmark.py --task $(TASK)

perf: install  ## GPU micro-benchmarks (training, estimate, oracle); JSON under runs/benchmarks
	$(PY) experiments/bench/bench_train.py --out runs/benchmarks/train.json
	$(PY) experiments/bench/bench_estimate.py --out runs/benchmarks/estimate.json
	$(PY) experiments/bench/bench_oracle.py --out runs/benchmarks/oracle.json

clean:  ## remove the virtualenv, caches and run outputs
	rm -rf $(VENV) runs .pytest_cache .hypothesis *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
