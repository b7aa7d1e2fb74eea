"""`python -m distancenet_ops.info`: versions, build configuration and the status of every backend."""

import json
import os
import platform
import sys
from pathlib import Path

import torch


KNOBS = ("DISTANCENET_OPS_BACKEND", "DISTANCENET_OPS_CPU_ISA", "DISTANCENET_OPS_CUDA_LAYOUT",
         "DISTANCENET_OPS_CUDA_FORWARD_TILE", "DISTANCENET_OPS_CUDA_BACKWARD_CB",
         "DISTANCENET_OPS_CUDA_BACKWARD_GROUPS", "DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS",
         "DISTANCENET_OPS_CUDA_BACKWARD_NTILES", "DISTANCENET_OPS_CUDA_F32_SPLIT",
         "DISTANCENET_OPS_CUDA_TRANSPOSE", "DISTANCENET_OPS_CUDA_FORWARD_COPY", "DISTANCENET_OPS_CUDA_BACKWARD_COPY",
         "DISTANCENET_OPS_CUDA_PATCH",
         "DISTANCENET_OPS_TRITON_LAYOUT",
         "DISTANCENET_OPS_TRITON_F32", "DISTANCENET_OPS_TRITON_FORWARD", "DISTANCENET_OPS_TRITON_TRANSPOSE",
         "DISTANCENET_OPS_TRITON_AUTOTUNE", "DISTANCENET_OPS_TRITON_COMPILE_THREADS", "DISTANCENET_OPS_TRITON_EAGER")


def collect() -> dict:
    import importlib

    import distancenet_ops

    correlation_module = importlib.import_module("distancenet_ops.correlation")  # the module, not the function

    config_path = Path(correlation_module.__file__).with_name("_build_config.json")
    info = {
        "distancenet_ops": distancenet_ops.__version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "cuda_devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())],
        "build": json.loads(config_path.read_text()) if config_path.exists() else None,
        "extension": distancenet_ops.build_info() or None,
        "backends": distancenet_ops.available_backends(),
        # the knobs that change which kernels run (unset: the defaults)
        "settings": {name: os.environ.get(name) for name in KNOBS},
    }
    try:
        import triton
        info["triton"] = triton.__version__
    except ImportError:
        info["triton"] = None
    return info


def main() -> None:
    info = collect()
    if "--json" in sys.argv[1:]:
        print(json.dumps(info, indent=1))
        return
    width = 16
    for key in ("distancenet_ops", "python", "platform", "torch", "torch_cuda", "triton"):
        print(f"{key:<{width}} {info[key]}")
    print(f"{'cuda devices':<{width}} {', '.join(info['cuda_devices']) or 'none'}")
    build = info["build"]
    print(f"{'built against':<{width}} " + (f"torch {build['torch']}, CUDA {build['cuda'] or 'no'}"
                                             f"{', archs ' + build['cuda_archs'] if build.get('cuda_archs') else ''}"
                                             if build else "not built in this tree"))
    if info["extension"]:
        print(f"{'extension':<{width}} {info['extension']}")
    print("backends:")
    for name, status in info["backends"].items():
        state = "available" if status["available"] else f"unavailable: {status['reason']}"
        print(f"  {name:<8} [{', '.join(status['devices'])}] {state}")
    chosen = {name: value for name, value in info["settings"].items() if value is not None}
    print("settings:        " + (", ".join(f"{k}={v}" for k, v in chosen.items()) or "defaults (no "
                                 "DISTANCENET_OPS_* variable set)"))


if __name__ == "__main__":
    main()
