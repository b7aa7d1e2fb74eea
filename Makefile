# `make demo`: set up, generate the built-in data set, train and evaluate DistanceNet (tiny preset).
# `make test`: set up, build, run the whole test suite (CPU; the Triton kernels through Triton's interpreter).
PYTHON ?= python3
TORCH_SPEC ?= torch==2.13.0
VENV := .venv
BIN := $(VENV)/bin
SOURCES := setup.py $(wildcard csrc/*.cpp csrc/cpu/*.cpp csrc/cuda/*.cu csrc/cuda/*.cuh)

.PHONY: all env build test test-fast demo bench info clean

all: build

$(VENV)/.env-ready: requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -r requirements.txt
	touch $@

env: $(VENV)/.env-ready

$(VENV)/.build-ready: $(VENV)/.env-ready $(SOURCES)
	$(BIN)/python -m pip install -q --no-build-isolation -e .
	touch $@

build: $(VENV)/.build-ready

info: build
	$(BIN)/python -m distancenet_ops.info

test: build
	$(BIN)/python -m distancenet_ops.info
	$(BIN)/python -m pytest -q tests
	TRITON_INTERPRET=1 $(BIN)/python -m pytest -q tests/test_correlation.py tests/test_correlation_triton.py -k triton

demo: build
	$(BIN)/python -m distancenet demo --out runs/demo

bench: build
	$(BIN)/python benchmarks/bench_correlation.py

clean:
	rm -rf build $(VENV) *.egg-info distancenet_ops/_C*.so distancenet_ops/_build_config.json
