"""Build distancenet-ops: the CPU extension always, the CUDA one where a CUDA toolchain and a CUDA torch exist.

Environment:
  DISTANCENET_OPS_FORCE_CUDA=1   build the CUDA kernels even without a visible GPU (needs nvcc and a CUDA torch)
  DISTANCENET_OPS_SKIP_CUDA=1    never build the CUDA kernels
  DISTANCENET_OPS_NO_EXTENSION=1 build nothing: the pure-torch and Triton backends still work
  TORCH_CUDA_ARCH_LIST           CUDA architectures (default: the GPUs present, else every one from 7.5 up that
                                 this nvcc supports)

A compile failure never fails the install: the package then installs without the extension and falls back to its
Triton and pure-torch backends, and `python -m distancenet_ops.info` says why.
"""

import glob
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from setuptools import find_packages, setup

ROOT = Path(__file__).parent.resolve()
PACKAGES = find_packages(include=["distancenet_ops", "distancenet_ops.*"]) + find_packages(
    where="models", include=["distancenet", "distancenet.*"]
)
PACKAGE_DIR = {"distancenet": "models/distancenet"}


def _flag(name):
    return os.environ.get(name, "0").lower() in ("1", "true", "yes", "on")


def _nvcc_archs(cuda_home):
    """Compute capabilities >= 7.5 that this nvcc can compile for, e.g. ['7.5', '8.0', ...]."""
    try:
        out = subprocess.run([os.path.join(cuda_home, "bin", "nvcc"), "--list-gpu-arch"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return ["7.5", "8.0", "8.6", "8.9", "9.0"]
    archs = []
    for line in out.split():
        if line.startswith("compute_"):
            digits = line[len("compute_"):].rstrip("afa")
            if digits.isdigit() and int(digits) >= 75:
                archs.append(f"{digits[:-1]}.{digits[-1]}")
    return sorted(set(archs), key=float)


def _is_toolkit_root(cuda_home):
    return cuda_home is not None and os.path.isfile(os.path.join(cuda_home, "include", "cuda_runtime.h"))


def _locate_cuda_toolkit():
    """Point torch's extension builder at the real toolkit where its guess would miss it.

    Without CUDA_HOME / CUDA_PATH, torch takes the parent of the `nvcc` on PATH, which is wrong when that nvcc is a
    wrapper script that execs the real one, or a link farm: the build then fails on cuda_runtime.h or -lcudart. nvcc
    itself knows where it lives (`_HERE_` in its --dryrun output). Must run before torch.utils.cpp_extension is
    imported: it reads the variable once, at import.
    """
    if os.environ.get("CUDA_HOME") or os.environ.get("CUDA_PATH"):
        return
    nvcc = shutil.which("nvcc")
    if nvcc is None or _is_toolkit_root(os.path.dirname(os.path.dirname(nvcc))):
        return
    try:
        dryrun = subprocess.run([nvcc, "--dryrun", "-E", "-x", "cu", os.devnull], capture_output=True, text=True,
                                timeout=60)
    except (OSError, subprocess.SubprocessError):
        return
    for line in (dryrun.stdout + dryrun.stderr).splitlines():
        if line.startswith("#$ _HERE_="):
            root = os.path.dirname(line.split("=", 1)[1].strip())
            if _is_toolkit_root(root):
                os.environ["CUDA_HOME"] = root
                print(f"distancenet-ops: {nvcc} runs the toolkit in {root}; building with CUDA_HOME={root}")
            return


# torch's CUDA headers (ATen/cuda/CUDAContext.h) include these library headers, which a toolkit of nvcc and the
# runtime alone lacks; pip's CUDA builds of torch carry them in the nvidia-* wheels they depend on.
_LIBRARY_HEADERS = ("cublas_v2.h", "cublasLt.h", "cusparse.h", "cusolverDn.h")


def _library_include_dirs(cuda_home):
    """Include folders of the nvidia-* wheels that hold the library headers missing from the toolkit."""
    missing = [h for h in _LIBRARY_HEADERS if not os.path.isfile(os.path.join(cuda_home, "include", h))]
    spec = importlib.util.find_spec("nvidia") if missing else None
    if spec is None or not spec.submodule_search_locations:
        return []
    dirs = []
    for location in spec.submodule_search_locations:
        for include in sorted(glob.glob(os.path.join(location, "*", "include"))):
            if any(os.path.isfile(os.path.join(include, h)) for h in missing) and include not in dirs:
                dirs.append(include)
    return dirs


def _extension_modules():
    if _flag("DISTANCENET_OPS_NO_EXTENSION"):
        print("distancenet-ops: DISTANCENET_OPS_NO_EXTENSION=1, building no extension")
        return [], {}
    _locate_cuda_toolkit()
    import torch
    from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension

    with_cuda = torch.version.cuda is not None and CUDA_HOME is not None
    if _flag("DISTANCENET_OPS_SKIP_CUDA"):
        with_cuda = False
    elif _flag("DISTANCENET_OPS_FORCE_CUDA"):
        if torch.version.cuda is None or CUDA_HOME is None:
            sys.exit("distancenet-ops: DISTANCENET_OPS_FORCE_CUDA=1 but "
                     + ("this torch is a CPU build" if torch.version.cuda is None else "no CUDA toolchain was found"))
        with_cuda = True

    sources = ["csrc/correlation.cpp", "csrc/cpu/correlation.cpp"]
    define_macros = []
    # torch's headers need C++20 from 2.14 on; older ones build as C++17 (what older nvcc versions support).
    torch_major_minor = tuple(int(part) for part in torch.__version__.split(".")[:2])
    std = "-std=c++20" if torch_major_minor >= (2, 14) else "-std=c++17"
    cxx_flags = ["-O3", "-fopenmp", std]
    extra_link = ["-fopenmp"]
    archs = ""
    include_dirs = []
    if with_cuda:
        include_dirs = _library_include_dirs(CUDA_HOME)
        if include_dirs:
            print(f"distancenet-ops: CUDA library headers from {', '.join(include_dirs)}")
        if "TORCH_CUDA_ARCH_LIST" not in os.environ and not torch.cuda.is_available():
            os.environ["TORCH_CUDA_ARCH_LIST"] = ";".join(_nvcc_archs(CUDA_HOME)) + "+PTX"
        archs = os.environ.get("TORCH_CUDA_ARCH_LIST", "the GPUs present")
        sources.append("csrc/cuda/correlation.cu")
        define_macros.append(("DISTANCENET_OPS_WITH_CUDA", None))
    define_macros.append(("DISTANCENET_OPS_CUDA_ARCHS", f'"{archs}"'))
    print(f"distancenet-ops: building the CPU extension{' and the CUDA kernels for ' + archs if with_cuda else ''}"
          f" against torch {torch.__version__}")

    extension_class = CUDAExtension if with_cuda else CppExtension
    extra_compile_args = {"cxx": cxx_flags}
    if with_cuda:
        # No --use_fast_math: it flushes float32 subnormals to zero, and float32 in must give float32-accurate out.
        # --threads 0: nvcc compiles the architectures of TORCH_CUDA_ARCH_LIST in parallel, one thread a CPU (the
        # kernels are one .cu file, which ninja alone would compile one architecture after another)
        extra_compile_args["nvcc"] = ["-O3", std, "-lineinfo", "--expt-relaxed-constexpr", "--threads", "0"]
    library_include_dirs = list(include_dirs)  # CUDAExtension appends torch's and the toolkit's to include_dirs
    ext = extension_class("distancenet_ops._C", sources, define_macros=define_macros, include_dirs=include_dirs,
                          extra_compile_args=extra_compile_args, extra_link_args=extra_link)

    class TolerantBuildExtension(BuildExtension):
        """Installs the pure-Python package even when compiling fails, and records what was built."""

        def run(self):
            config = {"torch": torch.__version__, "cuda": torch.version.cuda if with_cuda else None,
                      "cuda_archs": archs if with_cuda else None, "cuda_home": CUDA_HOME if with_cuda else None,
                      "library_include_dirs": library_include_dirs, "error": None}
            try:
                super().run()
            except Exception as error:  # a broken toolchain must not leave the user with nothing
                config["error"] = f"{type(error).__name__}: {error}"
                print(f"distancenet-ops: WARNING: building the extension failed ({config['error']}); installing "
                      "without it: the Triton and pure-torch backends still work", file=sys.stderr)
            _write_atomically(ROOT / "distancenet_ops" / "_build_config.json", json.dumps(config, indent=1))

    return [ext], {"build_ext": TolerantBuildExtension.with_options(use_ninja=True)}


def _write_atomically(path, text):
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


ext_modules, cmdclass = _extension_modules()

setup(
    name="distancenet-ops",
    version="0.1.0",
    description="Fast FlowNet correlation (cost volume) for PyTorch, and the DistanceNet model built on it",
    packages=PACKAGES,
    package_dir=PACKAGE_DIR,
    python_requires=">=3.9",
    install_requires=["torch>=2.4", "numpy"],
    extras_require={
        "triton": ["triton"],
        "train": ["tqdm", "matplotlib", "pillow", "tensorboard"],
        "test": ["pytest", "pytest-benchmark"],
    },
    entry_points={"console_scripts": ["distancenet=distancenet.cli:main"]},
    ext_modules=ext_modules,
    cmdclass=cmdclass,
)
