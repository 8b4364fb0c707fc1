# Two commands matter: `make demo` and `make test`. Both run `setup` first.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
DFD := $(VENV)/bin/dfd
STAMP := $(VENV)/.installed
OUT ?= out
export DFD_CACHE_DIR ?= $(CURDIR)/.cache

.PHONY: setup test test-fast demo accuracy bench bench-e2e bench-bank bench-scaling bench-mesh bench-real bench-all \
	big-scan big-run real lint clean datasets dataset report

# Also the bytecode of the project's own modules (pip compiles only what it installs; where
# PYTHONDONTWRITEBYTECODE is set, as on our build machines, Python would otherwise compile every
# module again at each start: 0.1 s per command). Only changed files are compiled again.
setup: $(STAMP)
	@$(PY) -m compileall -q pipeline kernels benchmarks

# open3d-cpu links libusb-1.0; a fresh Debian has no copy, so install it with apt when root.
# The report's browser test drives Debian's chromium (Playwright cannot download its own here).
$(STAMP): pyproject.toml setup.py constraints.txt
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "setup: installing libusb-1.0-0 for open3d (apt)"; \
	    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || \
	      (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null); \
	  else echo "setup: libusb-1.0 is missing and we are not root; open3d will not import" >&2; fi; \
	fi
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "setup: installing chromium for the report's browser test (apt)"; \
	    apt-get install -y -q chromium >/dev/null 2>&1 || \
	      (apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null); \
	  else echo "setup: chromium is missing and we are not root; the browser test will be skipped" >&2; fi; \
	fi
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e ".[dev]"
	@touch $(STAMP)

test: setup
	$(PY) -m pytest -q

test-fast: setup
	$(PY) -m pytest -q -m "not slow and not cluster"

demo: setup
	$(DFD) demo --out $(OUT)/demo

# Δσ search of every backend against the plain OpenCV way; writes benchmarks/RESULTS.md.
# BENCH_ARGS="--quick" for a short run, "--sizes 640x480,2048x2048,4096x4096" for the big one.
BENCH_ARGS ?=
bench: setup
	$(DFD) bench $(BENCH_ARGS)

# every real stack in ../shared/data/real with defaults: depth and all-in-focus PNGs in out/real/
real: setup
	$(PY) -m benchmarks.real_data --out $(OUT)/real --docs docs/real

lint: setup
	$(VENV)/bin/ruff check pipeline kernels tests

clean:
	rm -rf $(OUT) .cache .pytest_cache

# Issue 5: a 13 × 8192 × 8192 uint16 scan (1.7 GB; not committed), and the end-to-end run with
# peak memory measured from outside. BIG_DEPTH_ARGS passes options to `dfd depth`.
BIG := datasets/generated/big-8k
BIG_DEPTH_ARGS ?=
big-scan: setup
	@test -f $(BIG)/dump/ground_truth_depth.npy || $(DFD) simulate --out $(BIG)/dump \
	  --size 8192x8192 --frames 13 --mosaic 4 --texture gravel --overwrite

big-run: big-scan
	$(PY) -m benchmarks.run_large_scan $(BIG)/dump $(BIG) -- $(BIG_DEPTH_ARGS)

# Accuracy against ground truth on rendered stacks; writes benchmarks/ACCURACY.md (geometric),
# benchmarks/ACCURACY_MRF.md, benchmarks/ACCURACY_DFF.md, their results/accuracy_*.json, and the
# sparsification curves of every method that ran in benchmarks/sparsification.png.
ACCURACY_ARGS ?= --table2
accuracy: setup
	$(PY) -m benchmarks.accuracy $(ACCURACY_ARGS)
	$(PY) -m benchmarks.accuracy --method mrf --out benchmarks/ACCURACY_MRF.md
	$(PY) -m benchmarks.accuracy --method dff --out benchmarks/ACCURACY_DFF.md
	$(PY) -m benchmarks.sparsification benchmarks/results/accuracy_*.json

# Whole processes: dfd ingest + dfd depth against benchmarks/plain_opencv_dfd.py on 13 × 640×480,
# 2048² and 4096² renders; writes benchmarks/E2E.md. E2E_ARGS="--sizes 640x480 --repeats 1".
E2E_ARGS ?=
bench-e2e: setup
	$(PY) -m benchmarks.e2e $(E2E_ARGS)

# The blur bank's ratio and cut against accuracy (14 scenes) and `dfd depth` time (2048²);
# writes benchmarks/BANK.md and benchmarks/bank_sweep.png.
bench-bank: setup
	$(PY) -m benchmarks.bank_sweep

# Chunked vs in-memory throughput, workers, tile size; writes benchmarks/SCALING.md.
bench-scaling: setup
	$(PY) -m benchmarks.scaling

# dfd mesh against Open3D/SciPy baselines (numbers in out/bench-mesh/results.json; MESH.md).
bench-mesh: setup
	$(PY) -m benchmarks.mesh_bench

# Uncalibrated sweeps, all-in-focus, registration and speed; writes benchmarks/results/*.json,
# benchmarks/REAL.md and the README tables.
bench-real: setup
	for b in uncalibrated aif registration speed report; do $(PY) -m benchmarks.real_stacks $$b || exit 1; done

# Every kernel benchmark and accuracy table, one after the other (never in parallel: they time).
# The large scan (`make big-run`, benchmarks/LARGE.md) is not in it.
bench-all: setup
	$(MAKE) --no-print-directory -j1 bench bench-e2e bench-bank accuracy bench-scaling bench-mesh bench-real

# Dataset runs (README "Dataset runs"): one descriptor per dataset in datasets/, one output
# folder per dataset in out/datasets/. `dfd run` skips every step whose inputs and parameters
# did not change, so a second `make datasets` does no work. `make -j datasets` runs them in
# parallel. datasets/large/ (the 8192² scan) is left out: `make dataset NAME=big-8k`.
DATASETS_OUT ?= $(OUT)/datasets
DATASET_NAMES := $(basename $(notdir $(wildcard datasets/*.toml)))
DATASET_TARGETS := $(addprefix dataset-,$(DATASET_NAMES))
RUN_ARGS ?=
.PHONY: $(DATASET_TARGETS)

datasets: $(DATASET_TARGETS)
	@$(DFD) report --datasets datasets --out $(DATASETS_OUT) --last-runs

$(DATASET_TARGETS): dataset-%: setup
	@$(DFD) run datasets/$*.toml --out $(DATASETS_OUT)/$* $(RUN_ARGS)

dataset: setup
	@test -n "$(NAME)" || { echo "usage: make dataset NAME=pcb-7 (a descriptor in datasets/ or datasets/large/)" >&2; exit 2; }
	@d=$$(ls datasets/$(NAME).toml datasets/large/$(NAME).toml 2>/dev/null | head -1); \
	  test -n "$$d" || { echo "make dataset: no datasets/$(NAME).toml or datasets/large/$(NAME).toml" >&2; exit 2; }; \
	  $(DFD) run $$d --out $(DATASETS_OUT)/$(NAME) $(RUN_ARGS)

# out/datasets/index.html and SUMMARY.md; after the runs when both are asked for (`make -j datasets report`).
report: setup $(if $(filter datasets,$(MAKECMDGOALS)),datasets)
	$(DFD) report --datasets datasets --out $(DATASETS_OUT)
