"""The backend registry: which implementations exist, whether each can run here, and why not.

A backend is a name, the device types it runs on, and a function (input1, input2, params) -> Tensor that is
differentiable for both inputs. `auto` takes the first available backend in AUTO_ORDER for the input's device;
DISTANCENET_OPS_BACKEND in the environment overrides it. Backends register themselves at import
(distancenet_ops/correlation.py for `torch`, `cpu`, `cuda`; distancenet_ops/triton/correlation.py for `triton`).
"""

import os
import warnings
from dataclasses import dataclass, field
from typing import Callable, Dict, Optional, Tuple

ENV_VAR = "DISTANCENET_OPS_BACKEND"
AUTO_ORDER = {"cuda": ("cuda", "triton", "torch"), "cpu": ("cpu", "torch")}
BUILD_HINT = ("build it with `pip install --no-build-isolation -e .` in the source tree "
              "(python -m distancenet_ops.info shows the build configuration)")


@dataclass
class Backend:
    name: str
    device_types: Tuple[str, ...]  # empty: every device type
    forward: Optional[Callable] = None
    reason: Optional[str] = None  # why it is unavailable; None when available
    extra_device_types: Tuple[str, ...] = field(default=())  # e.g. cpu for Triton's interpreter
    op: Optional[object] = None  # the torch.ops overload behind it, for opcheck (None for pure torch)

    @property
    def available(self) -> bool:
        return self.forward is not None and self.reason is None

    def runs_on(self, device_type: str) -> bool:
        return not self.device_types or device_type in self.device_types + self.extra_device_types


_REGISTRY: Dict[str, Backend] = {}
_warned = set()


def register(backend: Backend) -> None:
    _REGISTRY[backend.name] = backend


def names():
    return tuple(_REGISTRY)


def get(name: str) -> Backend:
    return _REGISTRY[name]


def available_backends() -> dict:
    """name -> {"available": bool, "devices": [...], "reason": str or None}."""
    return {
        name: {
            "available": b.available,
            "devices": list(b.device_types + b.extra_device_types) or ["any"],
            "reason": b.reason,
        }
        for name, b in _REGISTRY.items()
    }


def resolve(requested: str, device_type: str) -> Backend:
    """The backend to run for `requested` ("auto" or a name) on inputs of `device_type`; raises if it cannot run."""
    if not isinstance(requested, str):
        raise TypeError(f"correlation: backend must be a str, got {type(requested).__name__}")
    if requested == "auto":
        requested = os.environ.get(ENV_VAR, "auto") or "auto"
        if requested == "auto":
            return _auto(device_type)
    if requested not in _REGISTRY:
        raise ValueError(f"correlation: backend must be 'auto' or one of {sorted(_REGISTRY)}, got {requested!r}")
    backend = _REGISTRY[requested]
    if not backend.available:
        raise RuntimeError(f"correlation: backend {requested!r} is not available: {backend.reason}")
    if not backend.runs_on(device_type):
        raise RuntimeError(f"correlation: backend {requested!r} runs on {list(backend.device_types)} tensors, "
                           f"got {device_type} tensors")
    return backend


def _auto(device_type: str) -> Backend:
    order = AUTO_ORDER.get(device_type, ("torch",))
    for name in order:
        backend = _REGISTRY.get(name)
        if backend is not None and backend.available and backend.runs_on(device_type):
            if name != order[0] and (device_type, order[0]) not in _warned:
                _warned.add((device_type, order[0]))
                first = _REGISTRY.get(order[0])
                warnings.warn(f"distancenet_ops: the {order[0]!r} backend is not available "
                              f"({first.reason if first else 'not registered'}); using {name!r}. To get it, "
                              f"{BUILD_HINT}.", RuntimeWarning, stacklevel=4)
            return backend
    raise RuntimeError(f"correlation: no backend can run on {device_type} tensors")
