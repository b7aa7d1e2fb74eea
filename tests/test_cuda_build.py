"""The CUDA build, checked where no GPU runs it: `make cuda-check` builds the extension against a CUDA build of torch
and runs these with EXPECT_CUDA_BUILD set to the architectures it asked for; elsewhere they skip unless the
extension was built with CUDA."""

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

import distancenet_ops

EXPECTED_ARCHS = os.environ.get("EXPECT_CUDA_BUILD")
BUILT_WITH_CUDA = bool((distancenet_ops.build_info() or {}).get("with_cuda"))
pytestmark = pytest.mark.skipif(not (EXPECTED_ARCHS or BUILT_WITH_CUDA),
                                reason="the extension was built without CUDA kernels (make cuda-check builds them)")


def extension_path() -> Path:
    return Path(distancenet_ops._C.__file__)


def build_config() -> dict:
    return json.loads(extension_path().with_name("_build_config.json").read_text())


def find_cuobjdump():
    """The toolkit's that built the extension, else PATH's, else the copy Triton bundles (a toolkit of nvcc alone
    may have none; tests/test_correlation_triton_compile.py asks Triton the same way)."""
    cuda_home, on_path = build_config().get("cuda_home"), shutil.which("cuobjdump")
    candidates = [Path(cuda_home, "bin", "cuobjdump")] if cuda_home else []
    candidates += [Path(on_path)] if on_path else []
    try:
        import triton
        candidates.append(Path(triton.knobs.nvidia.cuobjdump.path))  # Triton >= 3.4
    except (ImportError, AttributeError):
        pass
    return next((str(path) for path in candidates if path.is_file()), None)


def test_the_extension_was_built_with_cuda():
    config = build_config()
    assert config["error"] is None, config["error"]
    assert config["cuda"] == torch.version.cuda
    assert distancenet_ops.build_info()["with_cuda"] is True


@pytest.mark.parametrize("op", ["correlation", "correlation_backward"])
def test_every_op_has_a_cuda_kernel(op):
    assert torch._C._dispatch_has_kernel_for_dispatch_key(f"distancenet_ops::{op}", "CUDA")
    assert torch._C._dispatch_has_kernel_for_dispatch_key(f"distancenet_ops::{op}", "CPU")


def test_the_fatbinary_holds_machine_code_for_every_asked_architecture():
    archs = EXPECTED_ARCHS or distancenet_ops.build_info()["cuda_archs"]
    asked = {arch.replace(".", "") for arch in re.findall(r"\d+\.\d+", archs)}
    if not asked:
        pytest.skip(f"built for {archs!r} (the GPUs present), not a list of architectures")
    cuobjdump = find_cuobjdump()
    if cuobjdump is None:
        pytest.skip("no cuobjdump (in the toolkit that built the extension, on PATH or in Triton) to list it")
    listing = subprocess.run([cuobjdump, "--list-elf", str(extension_path())], capture_output=True, text=True,
                             check=True).stdout
    found = set(re.findall(r"\.sm_(\d+)a?\.cubin", listing))
    assert asked <= found, f"machine code for sm_{sorted(asked - found)} missing; cuobjdump lists {sorted(found)}"
    # sm_75 cannot run the tensor-core kernels (ldmatrix, cp.async): its code is the FFMA and gather kernels only;
    # from sm_80 on the tensor-core kernels are there
    for arch in sorted(asked):
        sass = subprocess.run([cuobjdump, "--dump-sass", "--gpu-architecture", f"sm_{arch}", str(extension_path())],
                              capture_output=True, text=True, check=True).stdout
        tensor_core = {op for op in ("HMMA", "LDSM", "LDGSTS") if op in sass}
        assert "FFMA" in sass
        assert tensor_core == (set() if int(arch) < 80 else {"HMMA", "LDSM", "LDGSTS"}), (arch, tensor_core)


CXX17_TORCH_INCLUDE = os.environ.get("CXX17_TORCH_INCLUDE")


@pytest.mark.skipif(not CXX17_TORCH_INCLUDE, reason="CXX17_TORCH_INCLUDE (a torch < 2.14's include folder) not set; "
                    "make cuda-check sets it to .venv's")
def test_cuda_sources_pass_the_cxx17_front_end(tmp_path):
    """setup.py builds as C++17 for torch before 2.14 (the device machines run 2.11) and as C++20 from 2.14, which
    the extension above was built against; a C++20-only construct (a defaulted operator==) once broke the device
    build unseen here. nvcc's front ends, host and device, at -std=c++17 against an older torch's headers."""
    include = Path(CXX17_TORCH_INCLUDE)
    version = (include / "torch" / "headeronly" / "version.h").read_text()
    major, minor = (int(re.search(rf"#define TORCH_VERSION_{part} (\d+)", version).group(1))
                    for part in ("MAJOR", "MINOR"))
    if (major, minor) >= (2, 14):
        pytest.skip(f"CXX17_TORCH_INCLUDE holds torch {major}.{minor}'s headers, which need C++20")
    # generated when torch is built with CUDA, so a CPU wheel's headers lack it; it only says the CUDA library of
    # c10 is a shared one
    stub = tmp_path / "stub" / "c10" / "cuda" / "impl" / "cuda_cmake_macros.h"
    stub.parent.mkdir(parents=True)
    stub.write_text("#pragma once\n#define C10_CUDA_BUILD_SHARED_LIBS\n")
    from torch.utils.cpp_extension import COMMON_NVCC_FLAGS
    # the CUDA library headers' folders setup.py found for the build above (its _library_include_dirs)
    library_includes = build_config().get("library_include_dirs", [])
    root = Path(__file__).resolve().parents[1]
    nvcc = Path(build_config()["cuda_home"] or "", "bin", "nvcc")
    command = [str(nvcc) if nvcc.is_file() else "nvcc", "-std=c++17", "-arch=compute_90", "-cuda", "-Xcicc", "-O0",
               *COMMON_NVCC_FLAGS, "-DTORCH_EXTENSION_NAME=_C", "-DTORCH_API_INCLUDE_EXTENSION_H",
               "-DDISTANCENET_OPS_WITH_CUDA", f"-I{include}", f"-I{include / 'torch' / 'csrc' / 'api' / 'include'}",
               f"-I{tmp_path / 'stub'}", *(f"-I{d}" for d in library_includes), f"-I{root / 'csrc'}",
               str(root / "csrc" / "cuda" / "correlation.cu"), "-o", str(tmp_path / "correlation.cu.ii")]
    result = subprocess.run(command, capture_output=True, text=True)
    errors = [line for line in (result.stdout + result.stderr).splitlines() if "error" in line]
    assert result.returncode == 0, "\n".join(errors[:10]) or result.stderr[-2000:]
