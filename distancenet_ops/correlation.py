"""The correlation op: public function and module, the compiled op's fake kernels, and the
registration of the `torch`, `cpu` and `cuda` backends.

Mapping from spatial-correlation-sampler's `SpatialCorrelationSampler(kernel_size=1, patch_size=P,
stride=s, padding=0, dilation_patch=s2)` (FlowNetC: patch_size=21, dilation_patch=2 on inputs it does not pad):
  patch_size = 2 * (max_displacement // stride2) + 1, dilation_patch = stride2, stride = stride1;
  its output is (B, P, P, H, W) and not divided by C: ours.view(B, P, P, Ho, Wo) * C * kernel_size**2 equals it
  (with our padding = max_displacement, which is what FlowNetC needs so that the output keeps the input size).
"""

import json
from pathlib import Path

import torch

from . import _backends
from ._autograd import register_correlation_autograd
from ._params import CorrelationParams, check_inputs, check_params
from . import reference

_OP_NAME = "distancenet_ops::correlation"


def _load_extension():
    """Import distancenet_ops._C (which registers the CPU/CUDA kernels); (module, None) or (None, reason)."""
    try:
        from . import _C
        return _C, None
    except ImportError as error:
        config_path = Path(__file__).with_name("_build_config.json")
        if not config_path.exists():
            return None, "the C++ extension is not built"
        config = json.loads(config_path.read_text())
        if config.get("error"):
            return None, f"building the C++ extension failed: {config['error']}"
        if config.get("torch") != torch.__version__:
            return None, (f"the C++ extension was built against torch {config.get('torch')} but torch "
                          f"{torch.__version__} is running; rebuild it ({error})")
        return None, f"the C++ extension failed to load: {error}"


_C, _EXTENSION_ERROR = _load_extension()


def build_info() -> dict:
    """What the loaded extension was compiled with ({} if none is loaded)."""
    return dict(_C.build_info()) if _C is not None else {}


def _has_kernel(dispatch_key: str) -> bool:
    return _C is not None and torch._C._dispatch_has_kernel_for_dispatch_key(_OP_NAME, dispatch_key)


def _compiled_forward(input1, input2, params: CorrelationParams):
    return torch.ops.distancenet_ops.correlation(input1, input2, *params.as_args())


if _C is not None:
    @torch.library.register_fake(_OP_NAME)
    def _correlation_fake(input1, input2, kernel_size, max_displacement, stride1, stride2, padding):
        params = CorrelationParams(kernel_size, max_displacement, stride1, stride2, padding)
        out_h, out_w = params.output_size(input1.shape[2], input1.shape[3])
        return input1.new_empty((input1.shape[0], params.side * params.side, out_h, out_w))

    @torch.library.register_fake("distancenet_ops::correlation_backward")
    def _correlation_backward_fake(grad_output, input1, input2, *args):
        return torch.empty_like(input1, memory_format=torch.contiguous_format), \
            torch.empty_like(input2, memory_format=torch.contiguous_format)

    # The extension registers the op's autograd in C++ (csrc/correlation.cpp); one built before it did gets the
    # same formula from Python.
    if not torch._C._dispatch_has_kernel_for_dispatch_key(_OP_NAME, "Autograd"):
        register_correlation_autograd(_OP_NAME, torch.ops.distancenet_ops.correlation_backward)


def _register_backends():
    _backends.register(_backends.Backend("torch", (), reference.correlation))
    cpu_reason = _EXTENSION_ERROR or (None if _has_kernel("CPU") else "the extension has no CPU kernel")
    op = torch.ops.distancenet_ops.correlation.default if _C is not None else None
    _backends.register(_backends.Backend("cpu", ("cpu",), _compiled_forward, cpu_reason, op=op))
    if _EXTENSION_ERROR:
        cuda_reason = _EXTENSION_ERROR
    elif not _has_kernel("CUDA"):
        cuda_reason = ("the extension was built without CUDA kernels (needs nvcc and a CUDA build of torch; "
                       "DISTANCENET_OPS_FORCE_CUDA=1 forces it)")
    elif not torch.cuda.is_available():
        cuda_reason = "no CUDA device is visible"
    else:
        cuda_reason = None
    _backends.register(_backends.Backend("cuda", ("cuda",), _compiled_forward, cuda_reason, op=op))


_register_backends()


def correlation(input1: torch.Tensor, input2: torch.Tensor, *, kernel_size: int = 1, max_displacement: int = 20,
                stride1: int = 1, stride2: int = 2, padding=None, backend: str = "auto") -> torch.Tensor:
    """The FlowNet (Caffe) correlation layer: a cost volume of D*D channels, D = 2*(max_displacement//stride2)+1.

    With k = kernel_size, r = (k-1)//2, d = max_displacement, s1 = stride1, s2 = stride2, P = padding (default d),
    R = d // s2, and f1p, f2p the inputs zero-padded by P on all four sides::

        out[b, (p+R)*D + (o+R), y, x] = 1/(k*k*C) * sum_{c, j<k, i<k} f1p[b, c, y*s1+d+j, x*s1+d+i]
                                                               * f2p[b, c, y*s1+d+j+p*s2, x*s1+d+i+o*s2]

    for p, o in [-R, R] (o, the horizontal displacement, is the fast index). The output is (B, D*D, Ho, Wo) with
    Ho = ceil((H + 2P - 2(d + r)) / s1), Wo likewise, contiguous, in the inputs' dtype (16-bit inputs accumulate in
    float32, float64 in float64). FlowNetC's layer is the default (k=1, d=20, s1=1, s2=2, P=20): 441 channels at
    the input's size.

    From spatial-correlation-sampler: patch_size = D, dilation_patch = s2, stride = s1, and its output
    (B, D, D, H, W) is ours.view(B, D, D, Ho, Wo) * C * k*k when it is given the inputs we pad ourselves.

    backend: "auto" (the fastest available for the inputs' device; DISTANCENET_OPS_BACKEND overrides it), or one of
    "cuda", "triton", "cpu", "torch" (see available_backends()).
    """
    params = check_params(kernel_size, max_displacement, stride1, stride2, padding)
    check_inputs(input1, input2, params)
    chosen = _backends.resolve(backend, input1.device.type)
    return chosen.forward(input1, input2, params)


class Correlation(torch.nn.Module):
    """nn.Module form of :func:`correlation` (no parameters)."""

    def __init__(self, kernel_size: int = 1, max_displacement: int = 20, stride1: int = 1, stride2: int = 2,
                 padding=None, backend: str = "auto"):
        super().__init__()
        self.params = check_params(kernel_size, max_displacement, stride1, stride2, padding)
        self.backend = backend

    @property
    def out_channels(self) -> int:
        return self.params.side ** 2

    def forward(self, input1: torch.Tensor, input2: torch.Tensor) -> torch.Tensor:
        p = self.params
        return correlation(input1, input2, kernel_size=p.kernel_size, max_displacement=p.max_displacement,
                           stride1=p.stride1, stride2=p.stride2, padding=p.padding, backend=self.backend)

    def extra_repr(self) -> str:
        p = self.params
        return (f"kernel_size={p.kernel_size}, max_displacement={p.max_displacement}, stride1={p.stride1}, "
                f"stride2={p.stride2}, padding={p.padding}, backend={self.backend!r}")
