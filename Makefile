# Two commands matter: `make demo` and `make test`. Both run `setup` first.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
DFD := $(VENV)/bin/dfd
STAMP := $(VENV)/.installed
OUT ?= out
export DFD_CACHE_DIR ?= $(CURDIR)/.cache

.PHONY: setup test test-fast demo accuracy bench bench-scaling big-scan big-run real lint clean

setup: $(STAMP)

# open3d-cpu links libusb-1.0; a fresh Debian has no copy, so install it with apt when root.
$(STAMP): pyproject.toml setup.py constraints.txt
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "setup: installing libusb-1.0-0 for open3d (apt)"; \
	    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || \
	      (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null); \
	  else echo "setup: libusb-1.0 is missing and we are not root; open3d will not import" >&2; fi; \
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
BIG_DEPTH_ARGS ?= --scheduler threads --workers 2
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

# Chunked vs in-memory throughput, workers, tile size; writes benchmarks/SCALING.md.
bench-scaling: setup
	$(PY) -m benchmarks.scaling
