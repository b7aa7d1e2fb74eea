"""distancenet_ops: the FlowNet correlation layer (cost volume) as a PyTorch op with CUDA, CPU, Triton and
pure-torch backends. See `correlation` and `python -m distancenet_ops.info`."""

from ._backends import available_backends
from ._params import CorrelationParams
from .correlation import Correlation, build_info, correlation
from . import triton  # noqa: F401  (registers the `triton` backend, or records why it cannot run)

__all__ = ["correlation", "Correlation", "available_backends", "build_info", "CorrelationParams"]
__version__ = "0.1.0"
