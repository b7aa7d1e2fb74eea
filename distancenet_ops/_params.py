"""Validated parameters of the correlation op and the shape arithmetic every backend shares."""

from dataclasses import dataclass

import torch

_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


@dataclass(frozen=True)
class CorrelationParams:
    kernel_size: int
    max_displacement: int
    stride1: int
    stride2: int
    padding: int

    @property
    def radius(self) -> int:
        """R = max_displacement // stride2: displacements run over -R..R in each direction."""
        return self.max_displacement // self.stride2

    @property
    def side(self) -> int:
        """D = 2R + 1; the output has D*D channels."""
        return 2 * self.radius + 1

    def output_size(self, height: int, width: int):
        """(Ho, Wo) = ceil((size + 2P - 2(d + r)) / stride1), as in the Caffe layer."""
        border = self.max_displacement + (self.kernel_size - 1) // 2
        return tuple(-(-(size + 2 * self.padding - 2 * border) // self.stride1) for size in (height, width))

    def as_args(self):
        return (self.kernel_size, self.max_displacement, self.stride1, self.stride2, self.padding)


def _check_int(name, value, minimum, what):
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"correlation: {name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"correlation: {name} must be {what}, got {value}")


def check_params(kernel_size, max_displacement, stride1, stride2, padding) -> CorrelationParams:
    _check_int("kernel_size", kernel_size, 1, "a positive odd int")
    if kernel_size % 2 == 0:
        raise ValueError(f"correlation: kernel_size must be odd (the patch has a centre), got {kernel_size}")
    _check_int("max_displacement", max_displacement, 0, "non-negative")
    _check_int("stride1", stride1, 1, "positive")
    _check_int("stride2", stride2, 1, "positive")
    if padding is None:
        padding = max_displacement
    _check_int("padding", padding, 0, "non-negative")
    return CorrelationParams(kernel_size, max_displacement, stride1, stride2, padding)


def check_inputs(input1, input2, params: CorrelationParams):
    """Raise a clear error for anything a backend cannot compute correctly."""
    for name, tensor in (("input1", input1), ("input2", input2)):
        if not isinstance(tensor, torch.Tensor):
            raise TypeError(f"correlation: {name} must be a torch.Tensor, got {type(tensor).__name__}")
        if tensor.dim() != 4:
            raise ValueError(f"correlation: {name} must be 4-D (batch, channels, height, width), "
                             f"got {tensor.dim()}-D with shape {tuple(tensor.shape)}")
        if tensor.dtype not in _FLOAT_DTYPES:
            raise TypeError(f"correlation: {name} must be float16, bfloat16, float32 or float64, got {tensor.dtype}")
    if input1.shape != input2.shape:
        raise ValueError(f"correlation: input1 and input2 must have the same shape, "
                         f"got {tuple(input1.shape)} and {tuple(input2.shape)}")
    if input1.dtype != input2.dtype:
        raise TypeError(f"correlation: input1 and input2 must have the same dtype, got {input1.dtype} and {input2.dtype}")
    if input1.device != input2.device:
        raise ValueError(f"correlation: input1 and input2 must be on the same device, "
                         f"got {input1.device} and {input2.device}")
    if input1.shape[1] == 0:
        raise ValueError("correlation: inputs must have at least one channel, got shape "
                         f"{tuple(input1.shape)}")
    out_h, out_w = params.output_size(input1.shape[2], input1.shape[3])
    if out_h <= 0 or out_w <= 0:
        border = params.max_displacement + (params.kernel_size - 1) // 2
        raise ValueError(
            f"correlation: the output would be empty ({out_h}x{out_w}): inputs of {input1.shape[2]}x{input1.shape[3]} "
            f"with padding {params.padding} must exceed twice max_displacement + kernel_size//2 = {2 * border} "
            "in height and width")
