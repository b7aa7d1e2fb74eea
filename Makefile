# `make demo`: set up, generate the built-in data set, train and evaluate DistanceNet (tiny preset).
# `make test`: set up, build, run the whole test suite (CPU; the Triton kernels through Triton's interpreter), and
#   where nvcc exists, `make cuda-check`.
# `make cuda-check`: build the CUDA kernels against a CUDA build of torch and check them without a GPU (below).
PYTHON ?= python3
TORCH_SPEC ?= torch==2.13.0
VENV := .venv
BIN := $(VENV)/bin
SOURCES := setup.py $(wildcard csrc/*.cpp csrc/cpu/*.cpp csrc/cuda/*.cu csrc/cuda/*.cuh)

.PHONY: all env build test demo bench info clean cuda-check cuda-check-run device-prebuild peer-sdist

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

# Most tests, and the Triton interpreter, run on one core: a pytest worker per core (-n auto) halves each suite on a
# 2-core machine (the CPU suite: 7 min 2 s serial, 3 min 6 s with -n auto).
# A worker per core leaves no core spare, and libgomp's threads spin for a while before they sleep at a barrier: a
# test whose OpenMP threads wait for one descheduled by the other worker's threads then runs up to ~90x slower (a
# 0.4 s test took 36 s, the CPU suite 4 min 34 s against 2 min 2 s with passive waits, on the 2-core AMD EPYC).
TEST_ENV := OMP_WAIT_POLICY=PASSIVE
test: build
	$(BIN)/python -m distancenet_ops.info
	$(TEST_ENV) $(BIN)/python -m pytest -q -n auto tests
	$(TEST_ENV) TRITON_INTERPRET=1 $(BIN)/python -m pytest -q -n auto tests/test_correlation.py \
		tests/test_correlation_triton.py -k triton
	$(MAKE) cuda-check

# The CUDA build where no GPU runs it: a second environment with a CUDA build of torch (CUDA_TORCH_SPEC, its CUDA
# release the same as nvcc's), a copy of the tree under build/ so that .venv's CPU build is untouched, the kernels
# compiled for CUDA_CHECK_ARCHS (sm_75: the FFMA kernels alone; sm_80 and sm_90: the tensor-core ones too) with
# setup.py's automatic toolkit and header discovery, then tests/test_cuda_build.py (machine code for every asked
# architecture, CUDA kernels registered) and the CPU suites against that torch.
CUDA_TORCH_SPEC ?= torch==2.14.1
CUDA_CHECK_ARCHS ?= 7.5;8.0;9.0
CUDA_VENV := .venv-cuda
CUDA_TREE := build/cuda-check

$(CUDA_VENV)/.env-ready:
	$(PYTHON) -m venv $(CUDA_VENV)
	$(CUDA_VENV)/bin/python -m pip install -q --upgrade pip
	$(CUDA_VENV)/bin/python -m pip install -q "$(CUDA_TORCH_SPEC)" ninja pybind11 numpy pytest pytest-xdist
	touch $@

# CUDA_CHECK=0 skips it (where the CUDA torch is not on local disk, its environment downloads ~3 GB)
CUDA_CHECK ?= 1

cuda-check:
	@if [ "$(CUDA_CHECK)" = 0 ]; then echo "cuda-check: CUDA_CHECK=0, skipped"; \
	elif command -v nvcc >/dev/null; then $(MAKE) cuda-check-run; else echo "cuda-check: no nvcc on PATH, skipped"; fi

# CXX17_TORCH_INCLUDE: .venv's torch (before 2.14) headers, for the sources' C++17 front-end check (setup.py builds
# as C++17 for the torch 2.11 of the device machines, as C++20 for the CUDA torch here).
cuda-check-run: $(CUDA_VENV)/.env-ready $(VENV)/.env-ready
	@# an environment made before its suites ran on a worker per core has no pytest-xdist
	$(CUDA_VENV)/bin/python -c 'import xdist' 2>/dev/null || $(CUDA_VENV)/bin/python -m pip install -q pytest-xdist
	mkdir -p $(CUDA_TREE)
	git ls-files -z -co --exclude-standard | tar --null --ignore-failed-read -cf - -T - | tar -xf - -C $(CUDA_TREE)
	cd $(CUDA_TREE) && DISTANCENET_OPS_FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST="$(CUDA_CHECK_ARCHS)" \
		$(CURDIR)/$(CUDA_VENV)/bin/python setup.py -q build_ext --inplace
	cd $(CUDA_TREE) && EXPECT_CUDA_BUILD="$(CUDA_CHECK_ARCHS)" CXX17_TORCH_INCLUDE="$$($(CURDIR)/$(BIN)/python -c \
		'import torch.utils.cpp_extension as c; print(c.include_paths()[0])')" \
		$(TEST_ENV) $(CURDIR)/$(CUDA_VENV)/bin/python -m pytest -q -n auto \
		tests/test_cuda_build.py tests/test_info.py tests/test_correlation_cpu.py tests/test_correlation.py

# The extension and the peer built here for the device machine (its Python and torch, sm_90a) into .carry/prebuilt,
# so that a device call spends its time on tests and timings, not on the 100-180 s build; device_run.sh uses them
# only where the sources and the torch match and the CUDA kernels load. Carry .carry with the call.
# the device machine's Python release (3.12): python3.12 on PATH, else pyenv's
DEVICE_PYTHON ?= $(shell for p in python3.12 "$$(PYENV_VERSION=$$(pyenv versions --bare 2>/dev/null | grep -m1 '^3\.12') \
	pyenv which python3.12 2>/dev/null)"; do [ -n "$$p" ] && "$$p" -c '' 2>/dev/null && { command -v "$$p"; break; }; done)
DEVICE_TORCH_SPEC ?= torch==2.11.0
DEVICE_VENV := .venv-device

$(DEVICE_VENV)/.env-ready:
	@[ -n "$(DEVICE_PYTHON)" ] || { echo "device-prebuild: no Python 3.12 found; set DEVICE_PYTHON"; exit 1; }
	$(DEVICE_PYTHON) -m venv $(DEVICE_VENV)
	$(DEVICE_VENV)/bin/python -m pip install -q "$(DEVICE_TORCH_SPEC)" ninja pybind11 numpy "setuptools<82"
	touch $@

# the peer's sdist for the device's side-by-side benchmark (device_run.sh builds it when .carry/ holds it)
peer-sdist:
	python3 benchmarks/fetch_peer_sdist.py

device-prebuild: $(DEVICE_VENV)/.env-ready
	PREBUILD_PYTHON=$(CURDIR)/$(DEVICE_VENV)/bin/python bash benchmarks/device_run.sh prebuild

demo: build
	$(BIN)/python -m distancenet demo --out runs/demo

bench: build
	$(BIN)/python benchmarks/bench_correlation.py

clean:
	rm -rf build $(VENV) $(CUDA_VENV) $(DEVICE_VENV) *.egg-info distancenet_ops/_C*.so distancenet_ops/_build_config.json
