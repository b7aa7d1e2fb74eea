"""The FlowNet correlation in plain PyTorch: the `torch` backend, the tests' oracle and the benchmarks' baseline.

For one vertical displacement p, every output row y correlates one row of input1 with one row of input2 shifted by
p*stride2. That is a batched matrix product of (Wr x C) by (C x Wp) per row, of which the correlation keeps only the
band of columns x*stride1 + d + o*stride2 (o = -R..R). A kernel_size k > 1 sums k x k of these per-pixel products,
which is an average pool over the full-resolution correlation. Runs on any device, differentiable by autograd.
"""

import torch
import torch.nn.functional as F

from ._params import CorrelationParams


def correlation(input1: torch.Tensor, input2: torch.Tensor, params: CorrelationParams) -> torch.Tensor:
    k, d, s1, s2, pad = params.kernel_size, params.max_displacement, params.stride1, params.stride2, params.padding
    batch, channels = input1.shape[:2]
    out_h, out_w = params.output_size(input1.shape[2], input1.shape[3])
    radius, side = params.radius, params.side

    compute_dtype = input1.dtype
    if input1.dtype in (torch.float16, torch.bfloat16) and input1.device.type == "cpu":
        compute_dtype = torch.float32  # CPU half matmuls are slow; accumulate in float32 as the kernels do
    # Scale before the product so float16 sums of C products stay in range, as the kernels' results do.
    f1 = F.pad(input1.to(compute_dtype) / channels, (pad, pad, pad, pad))
    f2 = F.pad(input2.to(compute_dtype), (pad, pad, pad, pad))
    padded_w = f2.shape[3]

    # Rows and columns of f1 whose products are needed: strided samples for k = 1, the full window for k > 1
    # (then reduced by a k x k, stride-s1 average pool).
    if k == 1:
        rows = d + s1 * torch.arange(out_h, device=f1.device)
        cols = d + s1 * torch.arange(out_w, device=f1.device)
    else:
        rows = d + torch.arange((out_h - 1) * s1 + k, device=f1.device)
        cols = d + torch.arange((out_w - 1) * s1 + k, device=f1.device)
    n_rows, n_cols = rows.numel(), cols.numel()

    # (B, n_rows, n_cols, C): one GEMM operand per row
    a = f1.index_select(2, rows).index_select(3, cols).permute(0, 2, 3, 1).reshape(batch * n_rows, n_cols, channels)
    # Column of f2 for output column x and horizontal displacement o.
    band = cols.view(-1, 1) + s2 * torch.arange(-radius, radius + 1, device=f1.device).view(1, -1)
    band = band.view(1, n_cols, side).expand(batch * n_rows, n_cols, side)
    planes = []
    for p in range(-radius, radius + 1):
        b = f2.index_select(2, rows + p * s2).permute(0, 2, 1, 3).reshape(batch * n_rows, channels, padded_w)
        products = torch.bmm(a, b)  # (B*n_rows, n_cols, Wp)
        planes.append(products.gather(2, band).view(batch, n_rows, n_cols, side))
    out = torch.stack(planes, dim=3)  # (B, n_rows, n_cols, D_vertical, D_horizontal)
    out = out.reshape(batch, n_rows, n_cols, side * side).permute(0, 3, 1, 2)
    if k > 1:
        out = F.avg_pool2d(out, kernel_size=k, stride=s1)
    return out.contiguous().to(input1.dtype)
