"""The `triton` backend of the correlation op: band-GEMM kernels for the forward and both gradients, registered as
`torch.ops.distancenet_ops.correlation_triton` and `correlation_triton_backward` (torch.library.triton_op, so that
torch.compile sees and keeps the kernels) with autograd.

The tiling (all three kernels). For one output row y and one vertical displacement p the correlation is a band of
a row GEMM: S = A^T B with A = f1[b, :, row, columns of the tile] (C x BLOCK_X) and B = f2[b, :, row + p*s2,
window] (C x BLOCK_N), of which only the band out[x_i, o] = S[i, h*i + o + R] is kept. A tile takes output columns
of one residue class x_i = x0 + g*i (g = s2/gcd(s1, s2), h = s1/gcd(s1, s2); FlowNetC: every other column, g = 2,
h = 1) so that the f2 columns of the whole band are consecutive multiples of s2: the window is the h*(BLOCK_X-1) + D
columns f2col(m) = f1col(0) + s2*(m - R), m = 0.., covered by chunks of BLOCK_N (FlowNetC, BLOCK_X = 32: 52 of one
64-wide chunk, so a third of the tensor-core work lands in the band). The GEMM is written transposed (window x tile)
so that the M side of tl.dot is BLOCK_N >= 64, which Hopper's warp-group MMA wants.
  forward:   program = (b, residue class and tile of BLOCK_Y output rows, residue class and tile of x). The rows
             of one class mod g share their f2 rows as the columns of one class share their f2 columns: f2 row q
             (image row row1(y_0) + s2*(q - R)) is displacement p = q - h*k of the tile's row y_k, so the
             h*(BLOCK_Y-1) + D rows q serve the whole row tile. BLOCK_P rows q are stacked along M and the
             tile's BLOCK_Y rows along N (one GEMM of (BLOCK_P*BLOCK_N) x (BLOCK_Y*BLOCK_X): each f2 chunk loaded
             serves BLOCK_Y output rows, each f1 chunk BLOCK_P rows q); it loops over the groups of q, the window
             chunks, the k*k patch offsets and C in BLOCK_K chunks (the pipelined loop), and stores the part of
             its accumulator inside both bands (0 <= p < D, 0 <= o + R < D) with a masked store.
  grad1:     program = (b*H + row, class and tile of input1 columns, C block): dot(f2 windows [BLOCK_C x
             (BLOCK_P*BLOCK_N)], the band of grad_out gathered as a dense [(BLOCK_P*BLOCK_N) x BLOCK_X] tile with
             zeros off the band), summed over the groups of p (innermost, pipelined) and the patch offsets that
             reach this row and column.
  grad2:     the same with the roles swapped: a tile of input2 columns gathers, over every p, the outputs that
             touched it (the f1 window of each and the band of grad_out read backwards in o).
Each output element and each gradient element is written by exactly one program (no atomics: deterministic), and
every element is written (no zero-fill). What bounds the speed: the tensor-core work, of which D/BLOCK_N is in the
band, and the L2 traffic of re-reading the inputs (each f2 row serves D output rows, loaded once per forward row
tile that reaches it, ~(D + BLOCK_Y - 1)/BLOCK_Y times, and the f1 tile once per group of BLOCK_P rows q);
the output's own bytes are the floor for 16-bit inputs (~0.05 ms for FlowNetC at batch 36 on an H100).

Precision: float32 inputs use tl.dot(input_precision="tf32x3") by default: three TF32 products per multiply-add
(hi*hi + hi*lo + lo*hi), which keeps float32-level error (~1e-6 relative, what the tests and the `cuda` backend
give) while still running on tensor cores; plain "tf32" (10-bit mantissa, ~1e-3 relative error, about 3x faster)
is used only when the caller opted into it with torch.set_float32_matmul_precision("high" or "medium"), the same
switch that lets torch.matmul use TF32. (DISTANCENET_OPS_TRITON_F32=presplit splits the inputs once before the
kernels instead of every operand tile inside them; see F32_MODES.) 16-bit inputs use native bf16/fp16 dots with
float32 accumulation; every output and gradient is rounded once to the input dtype. float64 is not supported
(Triton's dots stop at float32): it raises and names the `cuda` and `torch` backends. FP fusion (on by default
before Triton 3.10, off from 3.10) does not matter here: the kernels have no multiply-add for ptxas to contract, and
each kernel's first candidate in each dot precision compiles to the same sm_90 code either way
(tests/test_correlation_triton_compile.py), so the package leaves TRITON_DEFAULT_FP_FUSION to the user (Triton 3.9
warns once that it is unset).

Sizes (B, H, W and strides) are runtime arguments excluded from specialisation and from the autotune key, so a new
image size neither recompiles nor re-tunes; the key is (C, D, the patch size, stride1, stride2, the dot precision and
the dtypes). C is in the key and keeps the JIT's divisibility-by-16 specialisation: with it the channel masks are
known constant over 16-channel runs, so the tile loads become 16-byte cp.async copies in a software pipeline; without
it (C a runtime unknown) the 16-bit kernels were not pipelined at all (plain 2-byte loads) and float32 used 4-byte
copies (the sm_90 cubins of tests/test_correlation_triton_compile.py, compiled without a GPU, show both).
"""

import concurrent.futures
import contextlib
import math
import os
import re
import warnings

import torch
import triton
import triton.language as tl
from torch._library.triton import is_wrap_triton_enabled, set_wrap_triton_enabled
from torch.library import triton_op, wrap_triton

from .. import _backends
from .._autograd import register_correlation_autograd
from .._params import CorrelationParams, check_params
from .launcher import LaunchCache

INTERPRETED = os.environ.get("TRITON_INTERPRET") == "1"
_SUPPORTED_DTYPES = (torch.float16, torch.bfloat16, torch.float32)
_FORWARD_OP = "distancenet_ops::correlation_triton"
_BACKWARD_OP = "distancenet_ops::correlation_triton_backward"

# Block shapes: BLOCK_X tile columns, BLOCK_N window columns per chunk, BLOCK_P vertical displacements per GEMM
# (stacked along its M side in the forward, its K side in the backward: the f1 tile, or the gradient's output
# columns, are shared by all of them), BLOCK_K / BLOCK_C channels.
GPU_FORWARD_CANDIDATES = [
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 1, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 32}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 1, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 1, "BLOCK_N": 64, "BLOCK_P": 4, "BLOCK_K": 32}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 1, "BLOCK_N": 64, "BLOCK_P": 4, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    # 16-column tiles in 16-column window chunks: at FlowNetC (48 output columns per class, a band of 21) the
    # 32-wide tiles above compute 2 x 32 x 64 products per class row for 48 x 21 useful ones (25 %); 16 x 16
    # chunks compute 3 x 16 x 48 (44 %), for ~1.1x the f2 window loads per output column.
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 1, "BLOCK_N": 16, "BLOCK_P": 4, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 1, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 32}, num_warps=4, num_stages=3),
]
# Row tiles (BLOCK_Y > 1; FORWARD_MODES "rows"): the f2 rows of one class of output rows serve them all, so a tile of
# BLOCK_Y rows loads BLOCK_Y - 1 + D f2 rows per window chunk instead of BLOCK_Y * D (FlowNetC, BLOCK_Y = 4: 24
# against 84), for the same share of useful products (24 x 4 row pairs computed for 84, as 3 x 8 groups of p for 21).
GPU_ROW_CANDIDATES = [
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 32}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 2, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 32}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 16, "BLOCK_P": 4, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 8, "BLOCK_N": 16, "BLOCK_P": 4, "BLOCK_K": 32}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 32}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 2, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 32}, num_warps=8, num_stages=3),
    # 128 x 128 GEMMs: BLOCK_Y = 8 loads 28 f2 rows per window chunk for 8 output rows (3.5 row loads per output
    # row at BLOCK_Y = 4 and 1: 6 and 21), at 4 groups of 8 rows q for 3 (87.5 % of the q x k pairs in the band)
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 8, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 32}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 64}, num_warps=8, num_stages=3),
]
# (Tried and dropped, H100, 15a9033: once the copies skip window columns beyond the band, row tiles of 16 columns in
# 64-column chunks with more rows q a GEMM stage fewer bytes than the cuda forward's tile (BLOCK_Y = 4, BLOCK_P = 4:
# 1296 f2 and 576 f1 pixels an output row, against 2016 and 672), but 4 x 2 and 4 x 4 (four and eight warps) and
# 2 x 4 (eight) reached none of the three fastest in either dtype: the L2 traffic does not bound these kernels.)
# (And on the H100 at 9c60b4e, for the occupancy ncu found, two blocks of four warps an SM (v54): the bfloat16 picks
# with registers capped at 128 or 160 (maxnreg; spill-free, three or four blocks an SM) and two or three stages, and
# float32's pick at 168: none reached the three fastest either, so more warps an SM do not speed the loop up.)
# The flat kernel (the default forward) tunes over its own list. Of the 21 it tuned over until 8c5f386 (the one-row
# and row tiles above and four deeper pipelines) it keeps the nine that reached the tuner's three fastest in some
# H100 or H200 run at FlowNetC (v45-v61: batches 36, 9 and 8x256x48x64, both dtypes, NCHW band stores) and the
# first, the tests' and DISTANCENET_OPS_TRITON_AUTOTUNE=0's, small enough for every architecture and float32 mode;
# the other eleven never ranked, and each cost a compile per tuning key.
GPU_FLAT_CANDIDATES = [
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 1, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 32}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 1, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 1, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 64}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 1, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 32}, num_warps=4, num_stages=5),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 2, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 2, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 64}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 16, "BLOCK_P": 4, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 64}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 32}, num_warps=8, num_stages=4),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 32}, num_warps=4, num_stages=3),
    # 8-column tiles in one 32-column window chunk, for the channels-last output of LAYOUT "nhwc-all": the share
    # of useful products is D^2 / (padded QSPAN x padded SPAN), at FlowNetC 441 / (28 x 32) = 49 % over 8 rows and
    # 441 / (24 x 32) = 57 % over 4, against 441 / (24 x 48) = 38 % for float32's 16 x 4 pick and 441 / (22 x 64)
    # = 31 % for bfloat16's 32 x 1; and a pixel's band row, 21 consecutive output channels there, is one run of a
    # warp's lanes in one GEMM, where 16-column chunks split it over two or three GEMMs. (sm_90, Triton 3.6: with
    # eight warps the float32 128 x 64 ones need no spills, with four they spill.)
    triton.Config({"BLOCK_X": 8, "BLOCK_Y": 8, "BLOCK_N": 32, "BLOCK_P": 4, "BLOCK_K": 64}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 8, "BLOCK_Y": 8, "BLOCK_N": 32, "BLOCK_P": 4, "BLOCK_K": 32}, num_warps=8, num_stages=4),
    triton.Config({"BLOCK_X": 8, "BLOCK_Y": 4, "BLOCK_N": 32, "BLOCK_P": 4, "BLOCK_K": 64}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 8, "BLOCK_Y": 8, "BLOCK_N": 32, "BLOCK_P": 2, "BLOCK_K": 64}, num_warps=4, num_stages=4),
]
# The TMA forward (FORWARD_MODES "tma"): with one row q a GEMM (BLOCK_P = 1) both operands go from the copies' shared
# memory to the tensor cores; with BLOCK_P rows stacked along M the f2 box's (BLOCK_P, BLOCK_N) merge is a register
# reshape in Triton 3.6 (the sm_90 TTGIR), so those candidates read the f2 tile through registers.
GPU_TMA_CANDIDATES = [
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_K": 64}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_K": 32}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 2, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_K": 64}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 2, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 8, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_K": 32}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 8, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 4, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_K": 32}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 2, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 64}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 32, "BLOCK_Y": 1, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_K": 64}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_K": 32}, num_warps=4, num_stages=3),
]
GPU_BACKWARD_CANDIDATES = [
    triton.Config({"BLOCK_X": 32, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_C": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 32, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_C": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 32, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_C": 128}, num_warps=8, num_stages=2),
    triton.Config({"BLOCK_X": 32, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_C": 128}, num_warps=4, num_stages=3),
    # Candidates added after the first H100 timing of the nhwc layout (float32 backward 1.46x the cuda kernel):
    # smaller channel tiles (more programs in flight) and a deeper pipeline; the autotuner keeps whichever wins.
    triton.Config({"BLOCK_X": 32, "BLOCK_N": 64, "BLOCK_P": 1, "BLOCK_C": 32}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 32, "BLOCK_N": 64, "BLOCK_P": 2, "BLOCK_C": 64}, num_warps=4, num_stages=4),
    # 16-column tiles, 16-column window chunks (the forward's reasoning: 44 % of the products in the band, not 25)
    triton.Config({"BLOCK_X": 16, "BLOCK_N": 16, "BLOCK_P": 4, "BLOCK_C": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_N": 16, "BLOCK_P": 4, "BLOCK_C": 128}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_N": 16, "BLOCK_P": 8, "BLOCK_C": 64}, num_warps=4, num_stages=3),
    # eight warps on the same tiles, and 256 channels (the band of grad_out gathered once where C = 256): the CUDA
    # backward's float32 kernels, one block of six warps an SM, issued an instruction every 3.4 cycles and ran 1.37x
    # faster with twice the warps on the same staged rows (H100, v50)
    triton.Config({"BLOCK_X": 16, "BLOCK_N": 16, "BLOCK_P": 4, "BLOCK_C": 128}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_N": 16, "BLOCK_P": 4, "BLOCK_C": 256}, num_warps=8, num_stages=2),
    # 8-column tiles in one 32-column window chunk: a column's band of D = 21 window columns is 66 % of the chunk
    # (33 % for 32-column tiles in 64-column chunks, 44 % for 16 in 16), and a GEMM 8 columns wide is below
    # Triton's wgmma (sm_90, Triton 3.6 lowers it to mma.sync), whose three tf32x3 dots wait for each other
    # (benchmarks/device_cuda_notes.md v3.18); 85-171 registers in float32, no spills
    triton.Config({"BLOCK_X": 8, "BLOCK_N": 32, "BLOCK_P": 2, "BLOCK_C": 128}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 8, "BLOCK_N": 32, "BLOCK_P": 2, "BLOCK_C": 256}, num_warps=8, num_stages=2),
    triton.Config({"BLOCK_X": 8, "BLOCK_N": 32, "BLOCK_P": 1, "BLOCK_C": 128}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 8, "BLOCK_N": 32, "BLOCK_P": 2, "BLOCK_C": 64}, num_warps=4, num_stages=3),
    # around the float32 pick of the first GPU run of these (8 x 32 x 1 x 128, four warps, four stages: 1.52 ms for
    # grad1 at FlowNetC batch 36 on an H200, against 2.30 for the best wider tile on an H100 before): half and twice
    # the channels, and eight warps on it (71 registers instead of 103)
    triton.Config({"BLOCK_X": 8, "BLOCK_N": 32, "BLOCK_P": 1, "BLOCK_C": 64}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 8, "BLOCK_N": 32, "BLOCK_P": 1, "BLOCK_C": 256}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 8, "BLOCK_N": 32, "BLOCK_P": 1, "BLOCK_C": 128}, num_warps=8, num_stages=4),
]
# (Tried and dropped, H200, 888c7d5: 64- and 32-column tiles, which split the other input's tile once for 64 or 32
# columns of products in float32 instead of 16 and read 84 window columns for 64; none reached the three fastest of
# either gradient at FlowNetC, batch 36, where the 256-channel 16-column tile took 2.975 / 2.955 ms.)
# The window kernel (FORWARD_MODES): BLOCK_X output columns per tile and per window chunk alike, BLOCK_P
# displacements stacked along M, BLOCK_K channels; up to four tiles' accumulators of (BLOCK_P * BLOCK_X) x BLOCK_X.
GPU_WINDOW_CANDIDATES = [
    triton.Config({"BLOCK_X": 16, "BLOCK_P": 4, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_P": 8, "BLOCK_K": 32}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_P": 8, "BLOCK_K": 64}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_X": 16, "BLOCK_P": 4, "BLOCK_K": 32}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_X": 32, "BLOCK_P": 2, "BLOCK_K": 64}, num_warps=4, num_stages=3),
    triton.Config({"BLOCK_X": 32, "BLOCK_P": 4, "BLOCK_K": 32}, num_warps=8, num_stages=3),
]
# (tests/test_correlation_triton_compile.py compiles every GPU candidate for sm_90 and sm_80 without a GPU)
# The interpreter runs one config (tuning would run every one on the CPU): BLOCK_P = 32 covers every p of the tests
# in one GEMM, which the interpreter, paying per operation rather than per element, needs to finish in minutes;
# BLOCK_N = 32 is less than FlowNetC's band of 36 window columns, so the tests there go through the window chunking;
# four output rows a program in the default forward ("flat"; the nested kernel's "tiles" and "rows" run in their own
# tests).
if INTERPRETED:
    FORWARD_CANDIDATES = [triton.Config({"BLOCK_X": 16, "BLOCK_Y": 1, "BLOCK_N": 32, "BLOCK_P": 32, "BLOCK_K": 16})]
    # (the op runs the first; the tests also run the 8-column tile, whose band fits one window chunk)
    BACKWARD_CANDIDATES = [triton.Config({"BLOCK_X": 16, "BLOCK_N": 32, "BLOCK_P": 32, "BLOCK_C": 16}),
                           triton.Config({"BLOCK_X": 8, "BLOCK_N": 32, "BLOCK_P": 32, "BLOCK_C": 16})]
    WINDOW_CANDIDATES = [triton.Config({"BLOCK_X": 16, "BLOCK_P": 32, "BLOCK_K": 16})]
    ROW_CANDIDATES = [triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 32, "BLOCK_P": 32, "BLOCK_K": 16})]
    # (the op runs the first; the tests also run the 8-column tile, whose band fits one window chunk)
    FLAT_CANDIDATES = [ROW_CANDIDATES[0],
                       triton.Config({"BLOCK_X": 8, "BLOCK_Y": 4, "BLOCK_N": 32, "BLOCK_P": 32, "BLOCK_K": 16})]
    TMA_CANDIDATES = [triton.Config({"BLOCK_X": 16, "BLOCK_Y": 4, "BLOCK_N": 32, "BLOCK_P": 1, "BLOCK_K": 16}),
                      triton.Config({"BLOCK_X": 16, "BLOCK_Y": 2, "BLOCK_N": 32, "BLOCK_P": 4, "BLOCK_K": 16})]
else:
    FORWARD_CANDIDATES, BACKWARD_CANDIDATES = GPU_FORWARD_CANDIDATES, GPU_BACKWARD_CANDIDATES
    WINDOW_CANDIDATES, ROW_CANDIDATES = GPU_WINDOW_CANDIDATES, GPU_ROW_CANDIDATES
    FLAT_CANDIDATES, TMA_CANDIDATES = GPU_FLAT_CANDIDATES, GPU_TMA_CANDIDATES
# The autotuner times every candidate on a new key; DISTANCENET_OPS_TRITON_AUTOTUNE=0 keeps the first only, so that
# test runs on a GPU compile each new configuration once instead of once per candidate (tests/test_correlation_triton
# runs every candidate on its own).
AUTOTUNE = os.environ.get("DISTANCENET_OPS_TRITON_AUTOTUNE", "1") != "0"
_FORWARD_CONFIGS = FORWARD_CANDIDATES if AUTOTUNE else FORWARD_CANDIDATES[:1]
_BACKWARD_CONFIGS = BACKWARD_CANDIDATES if AUTOTUNE and not INTERPRETED else BACKWARD_CANDIDATES[:1]
_WINDOW_CONFIGS = WINDOW_CANDIDATES if AUTOTUNE else WINDOW_CANDIDATES[:1]
# "rows" tunes over the one-row tiles and the row tiles together (the interpreter: the row tile alone)
_ROWS_CONFIGS = (FORWARD_CANDIDATES if AUTOTUNE and not INTERPRETED else []) + (
    ROW_CANDIDATES if AUTOTUNE else ROW_CANDIDATES[:1])
# "flat" (the default) tunes over its own list (the interpreter runs its first)
_FLAT_CONFIGS = FLAT_CANDIDATES if AUTOTUNE and not INTERPRETED else FLAT_CANDIDATES[:1]
_TMA_CONFIGS = TMA_CANDIDATES if AUTOTUNE else TMA_CANDIDATES[:1]
# Threads that compile an autotuned kernel's candidates for a new tuning key, all at once before the autotuner
# times them (it compiles each when it first launches it, one after another: 12 candidates of the row tiles took
# 8.3 s on one core, 4.8 s on two, for sm_90 without a GPU). 1 leaves it to the autotuner.
_COMPILE_THREADS_KNOB = "DISTANCENET_OPS_TRITON_COMPILE_THREADS"


def _compile_threads() -> int:
    value = os.environ.get(_COMPILE_THREADS_KNOB)
    if value is None:
        return min(16, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"{_COMPILE_THREADS_KNOB} must be a positive integer, got {value!r}")
    return int(value)


COMPILE_THREADS = _compile_threads()
# How the kernels see their tensors (the kernels take any strides; this picks what the wrappers hand them):
#   "nhwc": the inputs and grad_output in channels-last layout, so that each tile column a kernel loads
#       is one contiguous run of channels (NCHW rows are read at stride s2, wasting half of every sector, and the
#       backward's band of grad_out gathers one element per channel plane); a conversion is one pass over a tensor.
#       On an H100 at FlowNetC, batch 36, it beat "given" in every case: float32 forward 4.47 vs 5.78 ms, backward
#       13.9 vs 18.2 ms; bfloat16 forward 2.40 vs 3.05 ms, backward 3.74 vs 7.82 ms (benchmarks/results/).
#   "given": the tensors as they come.
#   "nhwc-all" (default): also the output and the gradients written channels-last, then converted to the
#       caller's layout by the tiled transpose (_channels_first). A band is a diagonal of a forward GEMM's
#       accumulator, so its NCHW stores are one element a 32-byte sector and no lanes of a warp meet; channels-last
#       puts the band of a pixel in consecutive channels, and the stores coalesce. On the H100 at FlowNetC, batch 36
#       (correlation_gpu_h100_v61.log, one run), against "nhwc": forward 1.443 vs 1.710 ms float32, 0.687 vs 1.207
#       bfloat16; backward 5.506 vs 6.087 and 1.477 vs 2.121. (v48, 08e2869, it had lost: it then copied the
#       empty output into a channels-last buffer and converted with torch's permuted copies.)
#   "nhwc-out": the output alone written channels-last (the forward as "nhwc-all", the backward as "nhwc").
# All pass the test suite (the interpreter runs it for each); DISTANCENET_OPS_TRITON_LAYOUT picks one, and
# benchmarks/bench_correlation.py --variants times them side by side.
LAYOUTS = ("given", "nhwc", "nhwc-all", "nhwc-out")
LAYOUT = os.environ.get("DISTANCENET_OPS_TRITON_LAYOUT", "nhwc-all")
if LAYOUT not in LAYOUTS:
    raise ValueError(f"DISTANCENET_OPS_TRITON_LAYOUT must be one of {LAYOUTS}, got {LAYOUT!r}")
# How float32 reaches float32 accuracy on TF32 tensor cores (both three TF32 products per multiply-add):
#   "tf32x3" (default): tl.dot(input_precision="tf32x3"), which splits both operands into high and low parts inside
#       the kernel on every k-step, on their way from shared memory to the tensor cores;
#   "presplit": one pass over each input writes its TF32 high part and the float32 rest (channels-last, 2x the
#       input's bytes, freed after the call), and the kernels load both and run three plain TF32 dots, so the
#       operands go straight from memory to the tensor cores; the gathered grad_out band is split in registers.
#       Slower on the H100 at FlowNetC, batch 36: forward 2.776 vs 2.622 ms, backward 11.57 vs 6.43 ms
#       (benchmarks/results/correlation_gpu_h100_v43.log), so tf32x3 stays the default.
# (Tried and removed, H100 at f1defec, correlation_gpu_h100_v62.log: "split4", input1 written once as (high, rest)
# pairs and each k-step of the flat forward ONE TF32 dot over 4 x BLOCK_K, the f2 tile split in registers and joined
# to (h, h, l, l) against the pairs read as (h', l', h', l'). On sm_90 Triton 3.6 waits for each of tf32x3's three
# dots before the next (warp_group_dot_wait pendings = 0 after every one), and a loop of one dot keeps its wgmmas in
# flight, but the joined register operand costs more than the waits: batch 36 forward 2.040 against tf32x3's 1.181
# ms, and in benchmarks/bench_triton_f32_dot.py's tile GEMMs 1.13 against 0.55 ms.)
# (The precision is in the autotune key: presplit stages twice the bytes per tile, so a block shape tuned for tf32x3
# may not even fit its shared memory, and plain tf32 is limited elsewhere than tf32x3; each precision tunes its own.)
F32_MODES = ("tf32x3", "presplit")
F32_MODE = os.environ.get("DISTANCENET_OPS_TRITON_F32", "tf32x3")
if F32_MODE not in F32_MODES:
    raise ValueError(f"DISTANCENET_OPS_TRITON_F32 must be one of {F32_MODES}, got {F32_MODE!r}")
# Which forward kernel takes the calls it applies to:
#   "flat" (default): _correlation_forward_flat, the tiles kernel's GEMMs with its four loops (groups of rows q,
#       window chunks, patch offsets, channel blocks) flattened into one, so that the software pipeline does not
#       drain between GEMMs, tuned over its own block shapes (GPU_FLAT_CANDIDATES, _FLAT_CONFIGS). On the H100
#       at FlowNetC (run of 70c9501, forward ms, "flat" / "rows" / "tiles"): float32 batch 36 1.785 / 2.004 / 2.657,
#       batch 9 0.519 / 0.580 / 0.707; bfloat16 batch 36 1.213 / 1.289 / 1.296, batch 9 0.292 / 0.348 / 0.349;
#   "rows": _correlation_forward_kernel (nested loops) tuned over one-row tiles (FORWARD_CANDIDATES) and row tiles
#       (ROW_CANDIDATES: BLOCK_Y output rows a program, which load each f2 row once for all of them);
#   "tiles": the nested kernel over the one-row tiles alone, a program per tile of output columns of one output
#       row, which loads each window chunk of its band (KC = 3 of 16 columns at FlowNetC) and its f1 tile once per
#       chunk and group of p;
#   "windows": _correlation_forward_window_kernel, a program per window chunk, which loads the chunk once and
#       the KC f1 tiles whose bands meet it, so that every f2 column is loaded once per (y, p) instead of KC times
#       (at FlowNetC 80 instead of 144 f2 columns per class row and p), at the price of the dots of tiles beyond
#       the image edge; it needs stride1 to divide stride2 and D <= 3 * 16 + 1, else the flat kernel runs.
# (A "sheared" flat kernel, which stored each band through a cyclic shear of its accumulator (tl.gather) so that a
# warp's stores ran along x in one channel instead of one channel per element, lost everywhere on the H100 at
# 15a9033: batch 36 forward 2.052 against 1.732 ms in float32, 1.237 against 1.197 in bfloat16; removed.)
#   "tma": _correlation_forward_tma, the flat kernel's tiles and loop with its operand tiles copied by the Tensor
#       Memory Accelerator (sm_90+), where the inputs' channels-last copies can be viewed as boxes of one residue
#       class (tma_forward_applies); elsewhere the flat kernel runs. Not faster than "flat" on the H100 (batch 36,
#       float32 1.965 against 1.731 ms, bfloat16 1.209 against 1.207; correlation_gpu_h100_v58.log): the copies do
#       not bound the loop. Without its band stores it takes 0.822 / 0.530 ms against 1.813 / 1.124 with them
#       (bench_triton_epilogue.py, v60): the per-GEMM epilogue is half of the forward. Hoisting the stores' index
#       arithmetic out of the loop did not change that (bfloat16 1.133 against 1.124 ms; removed), so what costs is
#       the stores themselves: one 2- or 4-byte store a band element, each its own 32-byte sector of the NCHW
#       output (v61: into a channels-last output the bfloat16 stores cost 4 % of the kernel; hence LAYOUT
#       "nhwc-all"). Under "nhwc-out" it timed 1.889 / 0.712 ms against the flat kernel's 1.443 / 0.684.
FORWARD_MODES = ("tiles", "windows", "rows", "flat", "tma")
FORWARD_MODE = os.environ.get("DISTANCENET_OPS_TRITON_FORWARD", "flat")
if FORWARD_MODE not in FORWARD_MODES:
    raise ValueError(f"DISTANCENET_OPS_TRITON_FORWARD must be one of {FORWARD_MODES}, got {FORWARD_MODE!r}")
# How an NCHW tensor becomes the channels-last copy the kernels read (every layout but "given"):
#   "tiled" (default): _correlation_channels_last_kernel, one program per 64 x 64 tile of an image's channels x
#       pixels. On the H200 at FlowNetC, batch 36, it copies a float32 input in ~55 us under ncu (~3.6 TB/s), and
#       the calls went from 2.942 to 2.676 ms (float32) and 1.488 to 1.223 ms (bfloat16) forward, 7.065 to 6.601
#       and 2.559 to 2.062 ms backward (same run, notes v3.9);
#   "aten": tensor.contiguous(memory_format=torch.channels_last), whose two input copies of that forward took
#       ~0.37 ms (float32) and ~0.33 ms (bfloat16): the call's median against the autotuner's kernel-only time
#       (notes v3.8), about 1.2 and 0.7 TB/s against the 4.2 TB/s the device copies at.
TRANSPOSES = ("tiled", "aten")
TRANSPOSE = os.environ.get("DISTANCENET_OPS_TRITON_TRANSPOSE", "tiled")
if TRANSPOSE not in TRANSPOSES:
    raise ValueError(f"DISTANCENET_OPS_TRITON_TRANSPOSE must be one of {TRANSPOSES}, got {TRANSPOSE!r}")
# How an eager call reaches the kernels (torch.compile and every other tracer always take the registered ops):
#   "direct" (default): correlation() runs the ops' Python bodies through CorrelationTritonFunction, a plain
#       autograd.Function, where nothing but eager autograd can see the call (_runs_eagerly), and every launch of
#       an autotuned kernel after a signature's first goes through LAUNCHES (launcher.py);
#   "cached": the registered ops (torch.library's autograd, dispatcher and wrappers), with the cached launches;
#   "op": the registered ops, each launch through Triton's own launch path.
# Host time of a float32 call at 1x16x8x12 on an H200's host (bench_overhead.py, v69), op / cached / direct:
# forward 591 / 396 / 338 us, forward+backward 2527 / 1998 / 1621 us; at FlowNetC's batch 9 the eager bfloat16
# forward+backward took 2.640 / - / 1.788 ms (0.408 ms as a replayed CUDA graph: still host-bound).
EAGER_MODES = ("direct", "cached", "op")
EAGER = os.environ.get("DISTANCENET_OPS_TRITON_EAGER", "direct")
if EAGER not in EAGER_MODES:
    raise ValueError(f"DISTANCENET_OPS_TRITON_EAGER must be one of {EAGER_MODES}, got {EAGER!r}")
# What the tuned block shape depends on; image sizes and batch are deliberately absent (see the module docstring).
_TUNE_KEY = ["C", "D", "KSIZE", "S1", "S2", "PRECISION"]
_SIZE_ARGS = ["H", "W", "Ho", "Wo"]


@triton.jit(do_not_specialize=_SIZE_ARGS)
def _correlation_forward(
        f1_ptr, f2_ptr, f1lo_ptr, f2lo_ptr, out_ptr, scale,
        C, H, W, Ho, Wo,
        s1b, s1c, s1h, s1w, s2b, s2c, s2h, s2w, sob, soc, soh, sow,
        KSIZE: tl.constexpr, DISP: tl.constexpr, S1: tl.constexpr, S2: tl.constexpr, PAD: tl.constexpr,
        R: tl.constexpr, D: tl.constexpr, G: tl.constexpr, HSTEP: tl.constexpr, PRECISION: tl.constexpr,
        BLOCK_X: tl.constexpr, BLOCK_Y: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_P: tl.constexpr,
        BLOCK_K: tl.constexpr):
    # program (b * G * row tiles + class + G * row tile, class + G * column tile): output rows y_k = class +
    # G * (row tile * BLOCK_Y + k) and columns x_i = class + G * (tile * BLOCK_X + i). Its GEMM is
    # (BLOCK_P * BLOCK_N) x (BLOCK_Y * BLOCK_X): row r is f2 row q = q0 + r // BLOCK_N and window column m, column
    # n the output pixel (k, i) = (n // BLOCK_X, n % BLOCK_X). The rows of one class are the vertical twin of the
    # columns of one class: f2 row q of the program (image row row1(y_0) + S2 * (q - R)) is displacement p = q -
    # HSTEP * k of output row y_k, so the HSTEP * (BLOCK_Y - 1) + D rows q serve all BLOCK_Y output rows, each
    # loaded once for them all instead of once per output row (the band of the GEMM keeps 0 <= p < D as it keeps
    # 0 <= o + R < D).
    b, y0, first_x, n, y, x = _pixel_tile(Ho, Wo, G, BLOCK_Y, BLOCK_X)
    k = n // BLOCK_X
    i = n % BLOCK_X
    pixel_ok = (y < Ho) & (x < Wo)
    r = tl.arange(0, BLOCK_P * BLOCK_N)
    kk = tl.arange(0, BLOCK_K).to(tl.int64)
    SPAN: tl.constexpr = HSTEP * (BLOCK_X - 1) + D  # window columns the band of the tile touches
    QSPAN: tl.constexpr = HSTEP * (BLOCK_Y - 1) + D  # f2 rows the band of the row tile touches
    f1_offset = b.to(tl.int64) * s1b  # image b, in f1 and f1lo alike (and f2, f2lo)
    f2_offset = b.to(tl.int64) * s2b
    out_base = out_ptr + b.to(tl.int64) * sob
    for q0 in range(0, QSPAN, BLOCK_P):
        q = q0 + r // BLOCK_N
        for n0 in range(0, SPAN, BLOCK_N):
            m = n0 + r % BLOCK_N
            acc = tl.zeros((BLOCK_P * BLOCK_N, BLOCK_Y * BLOCK_X), dtype=tl.float32)
            for j in range(KSIZE):
                for ii in range(KSIZE):
                    pixels1, ok1, pixels2, ok2 = _gemm_operands(y, y0, first_x, i, pixel_ok, q, m, j, ii, H, W,
                                                                s1h, s1w, s2h, s2w, S1, S2, DISP, PAD, R, G, QSPAN,
                                                                SPAN)
                    a_offsets = f1_offset + pixels1[None, :] + kk[:, None] * s1c
                    b_offsets = f2_offset + pixels2[:, None] + kk[None, :] * s2c
                    for c0 in range(0, C, BLOCK_K):
                        a_mask = ((c0 + kk) < C)[:, None] & ok1[None, :]
                        b_mask = ((c0 + kk) < C)[None, :] & ok2[:, None]
                        acc = _gemm_step(f1_ptr, f2_ptr, f1lo_ptr, f2lo_ptr, a_offsets, a_mask, b_offsets, b_mask,
                                         acc, PRECISION)
                        a_offsets += BLOCK_K * s1c
                        b_offsets += BLOCK_K * s2c
            # keep the band: p + R = q - h*k and o + R = m - h*i, both in [0, D)
            _store_band(out_base, acc, q[:, None] - HSTEP * k[None, :], m[:, None] - HSTEP * i[None, :],
                        (y.to(tl.int64) * soh + x * sow)[None, :], pixel_ok[None, :], scale, D, soc)


# one kernel, two tuners: the default candidates, and those with the row tiles ("rows")
_correlation_forward_kernel = triton.autotune(configs=_FORWARD_CONFIGS, key=_TUNE_KEY)(_correlation_forward)
_correlation_forward_rows_kernel = triton.autotune(configs=_ROWS_CONFIGS, key=_TUNE_KEY)(_correlation_forward)


@triton.jit(do_not_specialize=_SIZE_ARGS)
def _correlation_forward_flat(
        f1_ptr, f2_ptr, f1lo_ptr, f2lo_ptr, out_ptr, scale,
        C, H, W, Ho, Wo,
        s1b, s1c, s1h, s1w, s2b, s2c, s2h, s2w, sob, soc, soh, sow,
        KSIZE: tl.constexpr, DISP: tl.constexpr, S1: tl.constexpr, S2: tl.constexpr, PAD: tl.constexpr,
        R: tl.constexpr, D: tl.constexpr, G: tl.constexpr, HSTEP: tl.constexpr, PRECISION: tl.constexpr,
        BLOCK_X: tl.constexpr, BLOCK_Y: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_P: tl.constexpr,
        BLOCK_K: tl.constexpr):
    # _correlation_forward's tiles and GEMMs (FORWARD_MODES "flat"), its four nested loops (groups of rows q, window
    # chunks, patch offsets, channel blocks) run as one: step t is channel block t % k_steps of GEMM t // k_steps.
    # Nested, the software pipeline covers only the channel loop, C / BLOCK_K steps (4-8 at FlowNetC), and fills
    # and drains for every GEMM; flat, the copies of the next GEMM's first blocks overlap the last dots of this
    # one, and each GEMM's band leaves from inside the loop when its last block is in.
    b, y0, first_x, n, y, x = _pixel_tile(Ho, Wo, G, BLOCK_Y, BLOCK_X)
    k = n // BLOCK_X
    i = n % BLOCK_X
    pixel_ok = (y < Ho) & (x < Wo)
    r = tl.arange(0, BLOCK_P * BLOCK_N)
    kk = tl.arange(0, BLOCK_K)
    SPAN: tl.constexpr = HSTEP * (BLOCK_X - 1) + D
    QSPAN: tl.constexpr = HSTEP * (BLOCK_Y - 1) + D
    CHUNKS: tl.constexpr = (SPAN + BLOCK_N - 1) // BLOCK_N
    PATCH: tl.constexpr = KSIZE * KSIZE
    GEMMS: tl.constexpr = (QSPAN + BLOCK_P - 1) // BLOCK_P * CHUNKS * PATCH
    k_steps = tl.cdiv(C, BLOCK_K)
    f1_offset = b.to(tl.int64) * s1b
    f2_offset = b.to(tl.int64) * s2b
    out_base = out_ptr + b.to(tl.int64) * sob
    a_channels = kk.to(tl.int64)[:, None] * s1c
    b_channels = kk.to(tl.int64)[None, :] * s2c
    acc = tl.zeros((BLOCK_P * BLOCK_N, BLOCK_Y * BLOCK_X), dtype=tl.float32)
    for t in range(0, GEMMS * k_steps):
        c0 = (t % k_steps) * BLOCK_K
        gemm = t // k_steps
        patch = gemm % PATCH
        j = patch // KSIZE
        ii = patch % KSIZE
        q = (gemm // PATCH // CHUNKS) * BLOCK_P + r // BLOCK_N
        m = (gemm // PATCH % CHUNKS) * BLOCK_N + r % BLOCK_N
        pixels1, ok1, pixels2, ok2 = _gemm_operands(y, y0, first_x, i, pixel_ok, q, m, j, ii, H, W,
                                                    s1h, s1w, s2h, s2w, S1, S2, DISP, PAD, R, G, QSPAN, SPAN)
        c_ok = (c0 + kk) < C
        a_offsets = f1_offset + c0.to(tl.int64) * s1c + pixels1[None, :] + a_channels
        b_offsets = f2_offset + c0.to(tl.int64) * s2c + pixels2[:, None] + b_channels
        acc = _gemm_step(f1_ptr, f2_ptr, f1lo_ptr, f2lo_ptr, a_offsets, c_ok[:, None] & ok1[None, :],
                         b_offsets, c_ok[None, :] & ok2[:, None], acc, PRECISION)
        if (t % k_steps == k_steps - 1) & (patch == PATCH - 1):  # the GEMM's last block: its band is done
            _store_band(out_base, acc, q[:, None] - HSTEP * k[None, :], m[:, None] - HSTEP * i[None, :],
                        (y.to(tl.int64) * soh + x * sow)[None, :], pixel_ok[None, :], scale, D, soc)
            acc = tl.zeros((BLOCK_P * BLOCK_N, BLOCK_Y * BLOCK_X), dtype=tl.float32)


_correlation_forward_flat_kernel = triton.autotune(configs=_FLAT_CONFIGS, key=_TUNE_KEY)(_correlation_forward_flat)


@triton.jit(do_not_specialize=["B", *_SIZE_ARGS])
def _correlation_forward_tma(
        f1_ptr, f2_ptr, f1lo_ptr, f2lo_ptr, out_ptr, scale,
        B, C, H, W, Ho, Wo, sob, soc, soh, sow,
        KSIZE: tl.constexpr, DISP: tl.constexpr, S1: tl.constexpr, S2: tl.constexpr, PAD: tl.constexpr,
        R: tl.constexpr, D: tl.constexpr, G: tl.constexpr, HSTEP: tl.constexpr, PRECISION: tl.constexpr,
        STORE: tl.constexpr, BLOCK_X: tl.constexpr, BLOCK_Y: tl.constexpr, BLOCK_N: tl.constexpr,
        BLOCK_P: tl.constexpr, BLOCK_K: tl.constexpr):
    # STORE: 1 in the op. For benchmarks/bench_triton_epilogue.py, which times where the epilogue's cost lies: 0 keeps
    # the loop, its copies and its dots but no band stores (one accumulator over all GEMMs, its sum stored once a
    # program; on the H100 the epilogues are 53-55 % of the kernel's time), 2 runs every band store with its mask
    # off (the instructions and the layout conversion without the memory traffic).
    # _correlation_forward_flat's tiles, GEMMs and loop with its operands copied by the Tensor Memory Accelerator:
    # one copy instruction a tile instead of a cp.async of 16 bytes, with its own 64-bit address, mask and
    # register hazards, for each thread and row (the flat kernel's H100 profile spends ~70 % of its stall samples
    # on that integer work and 2 % on its own copies; that was not the bound: FORWARD_MODES "tma" has the timings).
    # A tile's pixels are every S2-th (f2) or L-th (f1, L = lcm(stride1, stride2)) row and column of the image, so
    # each input is viewed as (B, H/s, s, W/s, s*C) with s = S2 or L, where such a tile is one box:
    # (b, row // s, row % s, column // s, (column % s) * C + channel).
    # The box's rows and columns outside the image read as zeros (the copy's out-of-bounds fill), which is the
    # op's zero padding; the host takes this kernel only where s divides H and W and BLOCK_K divides C, so that a
    # box never reaches a neighbouring row class or the next column's channels (correlation_triton).
    b, y0, first_x, n, y, x = _pixel_tile(Ho, Wo, G, BLOCK_Y, BLOCK_X)
    k = n // BLOCK_X
    i = n % BLOCK_X
    pixel_ok = (y < Ho) & (x < Wo)
    r = tl.arange(0, BLOCK_P * BLOCK_N)
    L: tl.constexpr = S1 * G
    SPAN: tl.constexpr = HSTEP * (BLOCK_X - 1) + D
    QSPAN: tl.constexpr = HSTEP * (BLOCK_Y - 1) + D
    CHUNKS: tl.constexpr = (SPAN + BLOCK_N - 1) // BLOCK_N
    PATCH: tl.constexpr = KSIZE * KSIZE
    GEMMS: tl.constexpr = (QSPAN + BLOCK_P - 1) // BLOCK_P * CHUNKS * PATCH
    f1_desc = _class_view(f1_ptr, B, C, H, W, L, BLOCK_Y, BLOCK_X, BLOCK_K)
    f2_desc = _class_view(f2_ptr, B, C, H, W, S2, BLOCK_P, BLOCK_N, BLOCK_K)
    f1lo_desc = _class_view(f1lo_ptr, B, C, H, W, L, BLOCK_Y, BLOCK_X, BLOCK_K)
    f2lo_desc = _class_view(f2lo_ptr, B, C, H, W, S2, BLOCK_P, BLOCK_N, BLOCK_K)
    k_steps = C // BLOCK_K
    out_base = out_ptr + b.to(tl.int64) * sob
    acc = tl.zeros((BLOCK_P * BLOCK_N, BLOCK_Y * BLOCK_X), dtype=tl.float32)
    for t in range(0, GEMMS * k_steps):
        c0 = (t % k_steps) * BLOCK_K
        gemm = t // k_steps
        patch = gemm % PATCH
        j = patch // KSIZE
        ii = patch % KSIZE
        q0 = (gemm // PATCH // CHUNKS) * BLOCK_P
        m0 = (gemm // PATCH % CHUNKS) * BLOCK_N
        row1 = y0 * S1 + DISP + j - PAD  # f1 row of the tile's first output row, then of f2 row q0
        col1 = S1 * first_x + DISP + ii - PAD  # f1 column of its first output column, then f2 column m0
        a = _class_box(f1_desc, b, row1, col1, c0, C, L, BLOCK_Y * BLOCK_X, BLOCK_K)
        bt = _class_box(f2_desc, b, row1 + S2 * (q0 - R), col1 + S2 * (m0 - R), c0, C, S2, BLOCK_P * BLOCK_N,
                        BLOCK_K)
        if PRECISION == "presplit":
            a_lo = _class_box(f1lo_desc, b, row1, col1, c0, C, L, BLOCK_Y * BLOCK_X, BLOCK_K)
            bt_lo = _class_box(f2lo_desc, b, row1 + S2 * (q0 - R), col1 + S2 * (m0 - R), c0, C, S2,
                               BLOCK_P * BLOCK_N, BLOCK_K)
            acc = _dot3(bt, bt_lo, a.T, a_lo.T, acc)
        else:
            acc = _dot(bt, a.T, acc, PRECISION)
        if STORE != 0:
            if (t % k_steps == k_steps - 1) & (patch == PATCH - 1):  # the GEMM's last block: its band is done
                q = q0 + r // BLOCK_N
                m = m0 + r % BLOCK_N
                stored = pixel_ok if STORE == 1 else pixel_ok & (scale < 0.0)  # (scale > 0: nothing, unknown here)
                _store_band(out_base, acc, q[:, None] - HSTEP * k[None, :], m[:, None] - HSTEP * i[None, :],
                            (y.to(tl.int64) * soh + x * sow)[None, :], stored[None, :], scale, D, soc)
                acc = tl.zeros((BLOCK_P * BLOCK_N, BLOCK_Y * BLOCK_X), dtype=tl.float32)
    if STORE == 0:
        total = tl.sum(tl.sum(acc, axis=1), axis=0)
        tl.store(out_base + y0 * soh + first_x * sow, total.to(out_ptr.dtype.element_ty))


_correlation_forward_tma_kernel = triton.autotune(configs=_TMA_CONFIGS, key=_TUNE_KEY)(_correlation_forward_tma)


@triton.jit
def _class_view(ptr, B, C, H, W, s: tl.constexpr, ROWS: tl.constexpr, COLUMNS: tl.constexpr,
                BLOCK_K: tl.constexpr):
    """A tensor descriptor of the contiguous channels-last image batch at ptr as (B, H/s, s, W/s, s*C), whose
    boxes are ROWS rows and COLUMNS columns of one residue class mod s by BLOCK_K channels."""
    row = W.to(tl.int64) * C  # (strides in 64 bits: a batch may hold more than 2**31 elements)
    return tl.make_tensor_descriptor(ptr, shape=[B, H // s, s, W // s, s * C],
                                     strides=[H * row, s * row, row, s * C, 1],
                                     block_shape=[1, ROWS, 1, COLUMNS, BLOCK_K])


@triton.jit
def _class_box(desc, b, row, col, c0, C, s: tl.constexpr, PIXELS: tl.constexpr, BLOCK_K: tl.constexpr):
    """The box of _class_view's descriptor whose first pixel is (row, col) (either may lie outside the image),
    channels c0.., as a (pixels, channels) tile."""
    row_class = (row % s + s) % s  # Triton's % truncates like C's; these are the floor residues
    col_class = (col % s + s) % s
    box = desc.load([b, (row - row_class) // s, row_class, (col - col_class) // s, col_class * C + c0])
    return box.reshape(PIXELS, BLOCK_K)


@triton.autotune(configs=_WINDOW_CONFIGS, key=_TUNE_KEY)
@triton.jit(do_not_specialize=_SIZE_ARGS)
def _correlation_forward_window_kernel(
        f1_ptr, f2_ptr, f1lo_ptr, f2lo_ptr, out_ptr, scale,
        C, H, W, Ho, Wo,
        s1b, s1c, s1h, s1w, s2b, s2c, s2h, s2w, sob, soc, soh, sow,
        KSIZE: tl.constexpr, DISP: tl.constexpr, S1: tl.constexpr, S2: tl.constexpr, PAD: tl.constexpr,
        R: tl.constexpr, D: tl.constexpr, G: tl.constexpr, PRECISION: tl.constexpr,
        BLOCK_X: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_K: tl.constexpr):
    # The forward with the roles of the loop turned (FORWARD_MODES "windows"; needs stride1 | stride2, so that a
    # tile of BLOCK_X output columns and a window chunk of BLOCK_X f2 columns advance by the same S2 * BLOCK_X
    # image columns). Program (b * Ho + y, class + G * w, group of BLOCK_P displacements) owns window chunk w: the
    # f2 columns S1*class + S2*(w*BLOCK_X + r - R) (+ patch offset), r < BLOCK_X, which are chunk k = w - t of
    # every tile t = w - k, k < KC, whose band reaches them. It loads that chunk once per channel block and the KC
    # f1 tiles, and runs one dot per tile: acc_k[(pl, r), i] is out[p, o = k*BLOCK_X + r - i - R, x_i(t)], a part of
    # the band no other program computes (deterministic, no atomics). The tiles kernel instead loads every chunk
    # of its window once per tile, KC times in all, and its f1 tile once per chunk and group of p.
    KC: tl.constexpr = (2 * BLOCK_X - 2 + D) // BLOCK_X  # window chunks one tile's band meets (_window_chunks)
    tl.static_assert(KC <= 4, "the window kernel keeps at most four tiles' accumulators")
    n_tiles = ((Wo + G - 1) // G + BLOCK_X - 1) // BLOCK_X  # tiles of one class
    pid_row = tl.program_id(0)
    pid_w = tl.program_id(1)
    b = pid_row // Ho
    y = pid_row % Ho
    cls = pid_w % G
    w = pid_w // G
    p0 = tl.program_id(2) * BLOCK_P
    r = tl.arange(0, BLOCK_P * BLOCK_X)
    i = tl.arange(0, BLOCK_X)
    kk = tl.arange(0, BLOCK_K).to(tl.int64)
    p_idx = p0 + r // BLOCK_X  # vertical displacement p = p_idx - R
    p_ok = p_idx < D
    unit2 = w * BLOCK_X + r % BLOCK_X  # class units of the window chunk's f2 columns, before the shift by R
    f1_offset = b.to(tl.int64) * s1b
    f2_offset = b.to(tl.int64) * s2b
    acc0 = tl.zeros((BLOCK_P * BLOCK_X, BLOCK_X), dtype=tl.float32)
    acc1 = tl.zeros((BLOCK_P * BLOCK_X, BLOCK_X), dtype=tl.float32)
    acc2 = tl.zeros((BLOCK_P * BLOCK_X, BLOCK_X), dtype=tl.float32)
    acc3 = tl.zeros((BLOCK_P * BLOCK_X, BLOCK_X), dtype=tl.float32)
    for j in range(KSIZE):
        row1, row1_ok, row2, row2_ok = _patch_rows(y, j, p_idx, p_ok, H, S1, S2, DISP, PAD, R)
        for ii in range(KSIZE):
            col0 = S1 * cls + DISP + ii - PAD  # image column of class unit 0 of f1 (and f2 before the shift)
            cols2 = col0 + S2 * (unit2 - R)
            ok2 = row2_ok & (cols2 >= 0) & (cols2 < W)
            b_offsets = f2_offset + (row2.to(tl.int64) * s2h + cols2 * s2w)[:, None] + kk[None, :] * s2c
            # f1 tiles t = w - k: output columns x = cls + G * (t * BLOCK_X + i), image columns col0 + S2 * unit
            a_row = f1_offset + row1.to(tl.int64) * s1h
            a_channels = kk[:, None] * s1c  # the channel block's offsets, advanced with it
            a_offsets0, ok10 = _window_tile(a_row, row1_ok, w - 0, i, cls, col0, G, S2, Wo, W, n_tiles, s1w, BLOCK_X)
            a_offsets1, ok11 = _window_tile(a_row, row1_ok, w - 1, i, cls, col0, G, S2, Wo, W, n_tiles, s1w, BLOCK_X)
            a_offsets2, ok12 = _window_tile(a_row, row1_ok, w - 2, i, cls, col0, G, S2, Wo, W, n_tiles, s1w, BLOCK_X)
            a_offsets3, ok13 = _window_tile(a_row, row1_ok, w - 3, i, cls, col0, G, S2, Wo, W, n_tiles, s1w, BLOCK_X)
            for c0 in range(0, C, BLOCK_K):
                c_ok = (c0 + kk) < C
                b_mask = c_ok[None, :] & ok2[:, None]
                bt = tl.load(f2_ptr + b_offsets, mask=b_mask, other=0.0)
                bt_lo = bt
                if PRECISION == "presplit":
                    bt_lo = tl.load(f2lo_ptr + b_offsets, mask=b_mask, other=0.0)
                # (one dot per tile: the KC accumulators are separate tensors, so the loop is spelled out)
                acc0 = _window_dot(f1_ptr, f1lo_ptr, a_offsets0 + a_channels, c_ok[:, None] & ok10[None, :],
                                   bt, bt_lo, acc0, PRECISION)
                if KC > 1:
                    acc1 = _window_dot(f1_ptr, f1lo_ptr, a_offsets1 + a_channels, c_ok[:, None] & ok11[None, :],
                                       bt, bt_lo, acc1, PRECISION)
                if KC > 2:
                    acc2 = _window_dot(f1_ptr, f1lo_ptr, a_offsets2 + a_channels, c_ok[:, None] & ok12[None, :],
                                       bt, bt_lo, acc2, PRECISION)
                if KC > 3:
                    acc3 = _window_dot(f1_ptr, f1lo_ptr, a_offsets3 + a_channels, c_ok[:, None] & ok13[None, :],
                                       bt, bt_lo, acc3, PRECISION)
                b_offsets += BLOCK_K * s2c
                a_channels += BLOCK_K * s1c
    out_base = out_ptr + b.to(tl.int64) * sob + y.to(tl.int64) * soh
    _store_window_band(out_base, acc0, 0, w, r, i, p_idx, cls, scale, G, D, Wo, n_tiles, soc, sow, BLOCK_X)
    if KC > 1:
        _store_window_band(out_base, acc1, 1, w, r, i, p_idx, cls, scale, G, D, Wo, n_tiles, soc, sow, BLOCK_X)
    if KC > 2:
        _store_window_band(out_base, acc2, 2, w, r, i, p_idx, cls, scale, G, D, Wo, n_tiles, soc, sow, BLOCK_X)
    if KC > 3:
        _store_window_band(out_base, acc3, 3, w, r, i, p_idx, cls, scale, G, D, Wo, n_tiles, soc, sow, BLOCK_X)


@triton.jit
def _gemm_operands(y, y0, first_x, i, pixel_ok, q, m, j, ii, H, W, s1h, s1w, s2h, s2w, S1: tl.constexpr,
                   S2: tl.constexpr, DISP: tl.constexpr, PAD: tl.constexpr, R: tl.constexpr, G: tl.constexpr,
                   QSPAN: tl.constexpr, SPAN: tl.constexpr):
    """(f1 offsets of the tile's output pixels, which of them exist, f2 offsets of the window's rows q and columns
    m, which of them exist and meet the band) at patch offset (j, ii), channel 0 of image 0: the operands of one
    GEMM of both tiles kernels (_correlation_forward and _correlation_forward_flat). Rows q >= QSPAN and columns
    m >= SPAN lie beyond the tile's band (p + R = q - h*k >= D, o + R = m - h*i >= D): masked, so that the copies
    do not fetch them (at FlowNetC a 64-column chunk holds a 16-column tile's 36 and a 32-column tile's 52)."""
    rows1 = y * S1 + DISP + j - PAD  # f1 row of each output pixel
    # f2 row q: displacement q - R of the f1 row of k = 0
    _, _, row2, row2_ok = _patch_rows(y0, j, q, q < QSPAN, H, S1, S2, DISP, PAD, R)
    col1 = S1 * first_x + DISP + ii - PAD  # f1 column of i = 0
    cols1 = col1 + S1 * G * i
    cols2 = col1 + S2 * (m - R)
    ok1 = pixel_ok & (rows1 >= 0) & (rows1 < H) & (cols1 >= 0) & (cols1 < W)
    ok2 = row2_ok & (m < SPAN) & (cols2 >= 0) & (cols2 < W)
    return rows1.to(tl.int64) * s1h + cols1 * s1w, ok1, row2.to(tl.int64) * s2h + cols2 * s2w, ok2


@triton.jit
def _gemm_step(f1_ptr, f2_ptr, f1lo_ptr, f2lo_ptr, a_offsets, a_mask, b_offsets, b_mask, acc,
               PRECISION: tl.constexpr):
    """acc + (f2 window block) @ (f1 tile block) for one channel block of the tiles kernels."""
    a = tl.load(f1_ptr + a_offsets, mask=a_mask, other=0.0)
    bt = tl.load(f2_ptr + b_offsets, mask=b_mask, other=0.0)
    if PRECISION == "presplit":  # f1 / f2 hold the TF32 high parts, f1lo / f2lo the rest
        a_lo = tl.load(f1lo_ptr + a_offsets, mask=a_mask, other=0.0)
        bt_lo = tl.load(f2lo_ptr + b_offsets, mask=b_mask, other=0.0)
        acc = _dot3(bt, bt_lo, a, a_lo, acc)
    else:
        acc = _dot(bt, a, acc, PRECISION)
    return acc


@triton.jit
def _patch_rows(y, j, p_idx, p_ok, H, S1: tl.constexpr, S2: tl.constexpr, DISP: tl.constexpr, PAD: tl.constexpr,
                R: tl.constexpr):
    """(f1 row, inside the image, f2 rows, inside the image) of patch row j for output row y and the
    displacements p_idx - R (both forward kernels)."""
    row1 = y * S1 + DISP + j - PAD
    row2 = row1 + (p_idx - R) * S2
    return row1, (row1 >= 0) & (row1 < H), row2, p_ok & (row2 >= 0) & (row2 < H)


@triton.jit
def _window_tile(a_row, row1_ok, t, i, cls, col0, G: tl.constexpr, S2: tl.constexpr, Wo, W, n_tiles, s1w,
                 BLOCK_X: tl.constexpr):
    """(f1 offsets of channel 0 as a row, which columns exist) of tile t of the window kernel: its class units
    t * BLOCK_X + i at image columns col0 + S2 * unit. A tile outside [0, n_tiles), or a row outside the image,
    loads nothing."""
    units = t * BLOCK_X + i
    cols1 = col0 + S2 * units
    # (scalar conditions join the vector ones through tl.where: see the tiles kernel)
    ok = tl.where(row1_ok & (t >= 0) & (t < n_tiles), (cls + G * units < Wo) & (cols1 >= 0) & (cols1 < W), False)
    return a_row + (cols1 * s1w)[None, :], ok


@triton.jit
def _window_dot(f1_ptr, f1lo_ptr, a_offsets, a_mask, bt, bt_lo, acc, PRECISION: tl.constexpr):
    """acc + (window chunk) @ (f1 tile) for one tile of the window kernel."""
    a = tl.load(f1_ptr + a_offsets, mask=a_mask, other=0.0)
    if PRECISION == "presplit":
        a_lo = tl.load(f1lo_ptr + a_offsets, mask=a_mask, other=0.0)
        acc = _dot3(bt, bt_lo, a, a_lo, acc)
    else:
        acc = _dot(bt, a, acc, PRECISION)
    return acc


@triton.jit
def _store_window_band(out_base, acc, k: tl.constexpr, w, r, i, p_idx, cls, scale, G: tl.constexpr,
                       D: tl.constexpr, Wo, n_tiles, soc, sow, BLOCK_X: tl.constexpr):
    """The band part of acc_k (window chunk w against tile t = w - k): o + R = k * BLOCK_X + r - i."""
    t = w - k
    x = cls + G * (t * BLOCK_X + i)
    x_ok = tl.where((t >= 0) & (t < n_tiles), x < Wo, False)
    _store_band(out_base, acc, p_idx[:, None], k * BLOCK_X + (r % BLOCK_X)[:, None] - i[None, :],
                (x * sow)[None, :], x_ok[None, :], scale, D, soc)


@triton.jit
def _store_band(out_base, acc, p_idx, band, pixel, pixel_ok, scale, D: tl.constexpr, soc):
    """Stores the entries of acc whose vertical and horizontal displacement indices p_idx (p + R) and band (o + R)
    both lie in [0, D), at pixels that exist, to output channel p_idx * D + band at pixel offset `pixel` (each
    argument broadcast to acc's shape): both forward kernels compute more of the GEMM than the band and keep only
    this part."""
    keep = (p_idx >= 0) & (p_idx < D) & (band >= 0) & (band < D) & pixel_ok
    channel = (p_idx * D + band).to(tl.int64)
    tl.store(out_base + channel * soc + pixel, (acc * scale).to(out_base.dtype.element_ty), mask=keep)


@triton.jit
def _channels_last_tile(x_ptr, y_ptr, pid, C, HW, BLOCK_C: tl.constexpr, BLOCK_P: tl.constexpr):
    """Program pid's tile of y[b, p, c] = x[b, c, p], for an NCHW-contiguous x and its channels-last copy y (H and
    W flattened to p): a BLOCK_C x BLOCK_P tile of one image, which Triton moves through shared memory so that the
    loads run along p and the stores along c, both coalesced. Programs are (b, channel tile, pixel tile) flattened
    onto axis 0, which has no 65535 limit."""
    p_tiles = tl.cdiv(HW, BLOCK_P)
    c_tiles = tl.cdiv(C, BLOCK_C)
    p = (pid % p_tiles) * BLOCK_P + tl.arange(0, BLOCK_P)
    c = (pid // p_tiles % c_tiles) * BLOCK_C + tl.arange(0, BLOCK_C)
    image = (pid // p_tiles // c_tiles).to(tl.int64) * C * HW
    ok = (c < C)[:, None] & (p < HW)[None, :]
    tile = tl.load(x_ptr + image + c[:, None].to(tl.int64) * HW + p[None, :], mask=ok)
    tl.store(y_ptr + image + p[None, :].to(tl.int64) * C + c[:, None], tile, mask=ok)


@triton.jit
def _correlation_channels_last_kernel(x_ptr, y_ptr, C, HW, BLOCK_C: tl.constexpr, BLOCK_P: tl.constexpr):
    """y = x in channels-last layout (_channels_last_tile). (The name carries "_correlation" so that
    device_run.sh's ncu filter sees it.)"""
    _channels_last_tile(x_ptr, y_ptr, tl.program_id(0), C, HW, BLOCK_C, BLOCK_P)


@triton.jit
def _correlation_channels_last_pair_kernel(x_ptr, y_ptr, x2_ptr, y2_ptr, C, HW, BLOCK_C: tl.constexpr,
                                           BLOCK_P: tl.constexpr):
    """The same copy of two tensors in one launch, x to y and x2 to y2, the grid's axis 1 choosing the pair: both
    inputs (or both gradients) of the op, since at small shapes each launch's host time outweighs its GPU time.
    A kernel of its own rather than the single copy with y passed twice: under torch.compile, functionalization
    gives each written argument its own buffer and copies both back, so the copy written by axis 0 would be
    overwritten by the untouched buffer of the alias (the H200 run v65: opcheck and torch.compile both wrong)."""
    x_ptr_of_pair = x_ptr
    y_ptr_of_pair = y_ptr
    if tl.program_id(1) == 1:
        x_ptr_of_pair = x2_ptr
        y_ptr_of_pair = y2_ptr
    _channels_last_tile(x_ptr_of_pair, y_ptr_of_pair, tl.program_id(0), C, HW, BLOCK_C, BLOCK_P)


@triton.jit
def _tf32_high(x):
    """x rounded to TF32 (10 mantissa bits, to nearest on the magnitude): exact on the tensor cores."""
    bits = x.to(tl.uint32, bitcast=True)
    return ((bits + 0x1000) & 0xFFFFE000).to(tl.float32, bitcast=True)


@triton.jit
def _split_kernel(x_ptr, high_ptr, low_ptr, n, BLOCK: tl.constexpr):
    """high = x rounded to TF32, low = x - high (exact in float32), over n contiguous elements."""
    offsets = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    ok = offsets < n
    x = tl.load(x_ptr + offsets, mask=ok, other=0.0)
    high = _tf32_high(x)
    tl.store(high_ptr + offsets, high, mask=ok)
    tl.store(low_ptr + offsets, x - high, mask=ok)


@triton.jit
def _dot3(a, a_lo, b, b_lo, acc):
    """acc + a @ b for float32 a = a + a_lo and b = b + b_lo split into TF32 high parts and float32 rests: three
    TF32 products (the small terms first; lo x lo, ~2^-22 relative, dropped), each operand straight from memory."""
    acc = tl.dot(a_lo, b, acc, input_precision="tf32")
    acc = tl.dot(a, b_lo, acc, input_precision="tf32")
    return tl.dot(a, b, acc, input_precision="tf32")


@triton.jit
def _band_dot(other, other_low_ptrs, other_mask, g, acc, PRECISION: tl.constexpr):
    """acc + other @ g for a gradient kernel: the other input's tile times the gathered band of grad_out; under
    "presplit" `other` is the TF32 high part, its rest is loaded from other_low_ptrs, and g is split here."""
    if PRECISION == "presplit":  # (an if/else: code after a return inside a constexpr if is still compiled)
        other_low = tl.load(other_low_ptrs, mask=other_mask, other=0.0)
        g_high = _tf32_high(g)
        acc = _dot3(other, other_low, g_high, g - g_high, acc)
    else:
        acc = _dot(other, g.to(other.dtype), acc, PRECISION)
    return acc


@triton.jit
def _dot(a, b, acc, PRECISION: tl.constexpr):
    """acc + a @ b with the input precision chosen by dot_precision."""
    if PRECISION == "native":
        acc = tl.dot(a, b, acc)
    elif PRECISION == "upcast":
        acc = tl.dot(a.to(tl.float32), b.to(tl.float32), acc, input_precision="ieee")
    else:
        acc = tl.dot(a, b, acc, input_precision=PRECISION)
    return acc


@triton.jit
def _column_tile(rows, G: tl.constexpr, BLOCK_X: tl.constexpr):
    """Program (b * rows + row, class + G * tile)'s batch, row and columns class + G * (tile * BLOCK_X + i): one
    residue class mod G, the only columns that one band meets."""
    pid_row = tl.program_id(0)  # rows first: axis 0 has no 65535 limit, and neighbouring rows share f2 rows in L2
    pid_x = tl.program_id(1)
    b = pid_row // rows
    row = pid_row % rows
    first = pid_x % G + G * ((pid_x // G) * BLOCK_X)
    i = tl.arange(0, BLOCK_X)
    return b, row, first, i, first + G * i


@triton.jit
def _pixel_tile(Ho, Wo, G: tl.constexpr, BLOCK_Y: tl.constexpr, BLOCK_X: tl.constexpr):
    """The forward program's batch, first row y_0, pixel index n and output pixels (y_n, x_n) = (row class +
    G * (row tile * BLOCK_Y + n // BLOCK_X), column class + G * (column tile * BLOCK_X + n % BLOCK_X)): BLOCK_Y
    rows of one residue class mod G by BLOCK_X columns of one, the pixels whose bands share f2 rows and columns.
    Program axis 0 is (b, row class, row tile), rows first (no 65535 limit there, and neighbouring programs share
    f2 rows in L2); axis 1 is (column class, column tile)."""
    row_tiles = tl.cdiv(tl.cdiv(Ho, G), BLOCK_Y)
    pid_row = tl.program_id(0)
    pid_x = tl.program_id(1)
    b = pid_row // (G * row_tiles)
    row_group = pid_row % (G * row_tiles)
    y0 = row_group % G + G * ((row_group // G) * BLOCK_Y)
    first_x = pid_x % G + G * ((pid_x // G) * BLOCK_X)
    n = tl.arange(0, BLOCK_Y * BLOCK_X)
    return b, y0, first_x, n, y0 + G * (n // BLOCK_X), first_x + G * (n % BLOCK_X)


@triton.jit
def _gradient_tile(H, C, S2: tl.constexpr, BLOCK_X: tl.constexpr, BLOCK_C: tl.constexpr):
    """The gradient pixels of program (b * H + row, class + S2 * tile, C block): batch b, input row `row`, its
    columns X_i (_column_tile) and a block of channels."""
    b, row, first_col, i, cols = _column_tile(H, S2, BLOCK_X)
    cc = tl.program_id(2) * BLOCK_C + tl.arange(0, BLOCK_C)
    return b, row, first_col, i, cols, cc, cc < C


@triton.jit
def _store_gradient_tile(ptr, values, b, row, cols, cc, c_ok, W, sxb, sxc, sxh, sxw):
    ptrs = (ptr + b.to(tl.int64) * sxb + cc.to(tl.int64)[:, None] * sxc + row.to(tl.int64) * sxh
            + cols[None, :] * sxw)
    tl.store(ptrs, values.to(ptr.dtype.element_ty), mask=c_ok[:, None] & (cols < W)[None, :])


@triton.autotune(configs=_BACKWARD_CONFIGS, key=_TUNE_KEY)
@triton.jit(do_not_specialize=_SIZE_ARGS)
def _correlation_grad1_kernel(
        go_ptr, f2_ptr, f2lo_ptr, g1_ptr, scale,
        C, H, W, Ho, Wo,
        sgb, sgc, sgh, sgw, s2b, s2c, s2h, s2w, sxb, sxc, sxh, sxw,
        KSIZE: tl.constexpr, DISP: tl.constexpr, S1: tl.constexpr, S2: tl.constexpr, PAD: tl.constexpr,
        R: tl.constexpr, D: tl.constexpr, PRECISION: tl.constexpr,
        BLOCK_X: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr):
    # program (b * H + row, class + S2 * tile, C block): grad1[b, c, row, X_i], X_i = class + S2*(tile*BLOCK_X + i).
    # GEMM: f2 [BLOCK_C x (BLOCK_P * BLOCK_N)] times the grad_out band [(BLOCK_P * BLOCK_N) x BLOCK_X], K index r
    # = (p_idx - p0) * BLOCK_N + (m - n0); the p loop is innermost so that the pipeliner overlaps its loads.
    b, row, first_col, i, cols, cc, c_ok = _gradient_tile(H, C, S2, BLOCK_X, BLOCK_C)
    r = tl.arange(0, BLOCK_P * BLOCK_N)
    SPAN = BLOCK_X - 1 + D
    f2_offset = b.to(tl.int64) * s2b + cc.to(tl.int64)[:, None] * s2c
    go_base = go_ptr + b.to(tl.int64) * sgb
    acc = tl.zeros((BLOCK_C, BLOCK_X), dtype=tl.float32)
    for j in range(KSIZE):
        # the output row y whose patch row j is this row, if any
        y_num = row + PAD - DISP - j
        y = tl.maximum(y_num, 0) // S1
        y_ok = (y_num >= 0) & (y_num % S1 == 0) & (y < Ho)
        for ii in range(KSIZE):
            x_num = cols + PAD - DISP - ii
            x = tl.maximum(x_num, 0) // S1
            x_ok = tl.where(y_ok, (x_num >= 0) & (x_num % S1 == 0) & (x < Wo), False)
            for n0 in range(0, SPAN, BLOCK_N):
                m = n0 + r % BLOCK_N
                cols2 = first_col + S2 * (m - R)
                # (m >= SPAN meets no column of the band: not fetched)
                cols2_ok = (m < SPAN) & (cols2 >= 0) & (cols2 < W)
                band = m[:, None] - i[None, :]  # o + R
                in_band = (band >= 0) & (band < D) & x_ok[None, :]
                for p0 in range(0, D, BLOCK_P):
                    p_idx = p0 + r // BLOCK_N
                    row2 = row + (p_idx - R) * S2
                    ok2 = (p_idx < D) & (row2 >= 0) & (row2 < H) & cols2_ok
                    offsets = f2_offset + (row2.to(tl.int64) * s2h + cols2 * s2w)[None, :]
                    f2 = tl.load(f2_ptr + offsets, mask=c_ok[:, None] & ok2[None, :], other=0.0)
                    channel = (p_idx[:, None] * D + band).to(tl.int64)
                    g = tl.load(go_base + channel * sgc + y.to(tl.int64) * sgh + x[None, :] * sgw,
                                mask=in_band & (p_idx < D)[:, None], other=0.0)
                    acc = _band_dot(f2, f2lo_ptr + offsets, c_ok[:, None] & ok2[None, :], g, acc, PRECISION)
    _store_gradient_tile(g1_ptr, acc * scale, b, row, cols, cc, c_ok, W, sxb, sxc, sxh, sxw)


@triton.autotune(configs=_BACKWARD_CONFIGS, key=_TUNE_KEY)
@triton.jit(do_not_specialize=_SIZE_ARGS)
def _correlation_grad2_kernel(
        go_ptr, f1_ptr, f1lo_ptr, g2_ptr, scale,
        C, H, W, Ho, Wo,
        sgb, sgc, sgh, sgw, s1b, s1c, s1h, s1w, sxb, sxc, sxh, sxw,
        KSIZE: tl.constexpr, DISP: tl.constexpr, S1: tl.constexpr, S2: tl.constexpr, PAD: tl.constexpr,
        R: tl.constexpr, D: tl.constexpr, PRECISION: tl.constexpr,
        BLOCK_X: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr):
    # program (b * H + row, class + S2 * tile, C block): grad2[b, c, row, X_i]. It gathers, over every p, the
    # outputs whose f2 sample is this pixel: f1 row = row - p*s2, f1 column = X_i - o*s2 = first_col + s2*(m - R),
    # so that o + R = R - (m - i): the grad1 GEMM with f1 for f2 and the band read backwards in o.
    b, row, first_col, i, cols, cc, c_ok = _gradient_tile(H, C, S2, BLOCK_X, BLOCK_C)
    r = tl.arange(0, BLOCK_P * BLOCK_N)
    SPAN = BLOCK_X - 1 + D
    f1_offset = b.to(tl.int64) * s1b + cc.to(tl.int64)[:, None] * s1c
    go_base = go_ptr + b.to(tl.int64) * sgb
    acc = tl.zeros((BLOCK_C, BLOCK_X), dtype=tl.float32)
    for j in range(KSIZE):
        for ii in range(KSIZE):
            for n0 in range(0, SPAN, BLOCK_N):
                m = n0 + r % BLOCK_N
                cols1 = first_col + S2 * (m - R)
                x_num = cols1 + PAD - DISP - ii
                x = tl.maximum(x_num, 0) // S1
                cols1_ok = (m < SPAN) & (cols1 >= 0) & (cols1 < W)  # (m >= SPAN: beyond the band, not fetched)
                x_ok = cols1_ok & (x_num >= 0) & (x_num % S1 == 0) & (x < Wo)
                band = m[:, None] - i[None, :]  # R - o
                in_band = (band >= 0) & (band < D)
                for p0 in range(0, D, BLOCK_P):
                    p_idx = p0 + r // BLOCK_N
                    row1 = row - (p_idx - R) * S2
                    row1_ok = (p_idx < D) & (row1 >= 0) & (row1 < H)
                    y_num = row1 + PAD - DISP - j  # the output row whose patch row j is row1, if any
                    y = tl.maximum(y_num, 0) // S1
                    y_ok = row1_ok & (y_num >= 0) & (y_num % S1 == 0) & (y < Ho)
                    offsets = f1_offset + (row1.to(tl.int64) * s1h + cols1 * s1w)[None, :]
                    f1_mask = c_ok[:, None] & (row1_ok & cols1_ok)[None, :]
                    f1 = tl.load(f1_ptr + offsets, mask=f1_mask, other=0.0)
                    channel = (p_idx[:, None] * D + (2 * R - band)).to(tl.int64)
                    g = tl.load(go_base + channel * sgc + (y.to(tl.int64) * sgh + x * sgw)[:, None],
                                mask=in_band & (y_ok & x_ok)[:, None], other=0.0)
                    acc = _band_dot(f1, f1lo_ptr + offsets, f1_mask, g, acc, PRECISION)
    _store_gradient_tile(g2_ptr, acc * scale, b, row, cols, cc, c_ok, W, sxb, sxc, sxh, sxw)


def dot_precision(dtype: torch.dtype) -> str:
    """The tl.dot input_precision for inputs of `dtype` (see the module docstring)."""
    if dtype == torch.bfloat16 and INTERPRETED:
        return "upcast"  # Triton's interpreter (3.9) computes bf16 dots wrongly; exact float32 products instead
    if dtype != torch.float32:
        return "native"
    if torch.get_float32_matmul_precision() != "highest":
        return "tf32"
    return F32_MODE  # (one of F32_MODES: "tf32x3" or "presplit")


_SPLIT_BLOCK = 1024


def _split_tf32(tensor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(TF32 high part, float32 rest) of a float32 tensor, both channels-last: the operands of "presplit"."""
    tensor = _channels_last(tensor)
    high, low = torch.empty_like(tensor), torch.empty_like(tensor)
    if tensor.numel() and _launches(tensor):
        with _device_guard(tensor):
            _launch(_split_kernel, (_ceil_div(tensor.numel(), _SPLIT_BLOCK),), tensor, high, low, tensor.numel(),
                    BLOCK=_SPLIT_BLOCK)
    return high, low


def _check_supported(input1: torch.Tensor, input2: torch.Tensor) -> None:
    for name, tensor in (("input1", input1), ("input2", input2)):
        if tensor.dim() != 4:
            raise ValueError(f"correlation: {name} must be 4-D (batch, channels, height, width), got shape "
                             f"{tuple(tensor.shape)}")
        if tensor.dtype == torch.float64:
            raise TypeError(f"correlation: the triton backend has no float64 kernels (Triton's dots stop at "
                            f"float32); use backend='cuda' or backend='torch' for float64 {name}")
        if tensor.dtype not in _SUPPORTED_DTYPES:
            raise TypeError(f"correlation: the triton backend takes float16, bfloat16 or float32 {name}, "
                            f"got {tensor.dtype}")
        if tensor.device.type != "cuda" and not (INTERPRETED and tensor.device.type == "cpu"):
            raise ValueError(f"correlation: the triton backend runs on CUDA tensors (CPU ones only with "
                             f"TRITON_INTERPRET=1), got {name} on {tensor.device}")
    if input1.shape != input2.shape or input1.dtype != input2.dtype or input1.device != input2.device:
        raise ValueError(f"correlation: input1 and input2 must have the same shape, dtype and device, got "
                         f"{tuple(input1.shape)} {input1.dtype} {input1.device} and "
                         f"{tuple(input2.shape)} {input2.dtype} {input2.device}")


def _device_guard(tensor: torch.Tensor):
    # Triton launches on the current device's current stream: make the tensors' device the current one.
    return torch.cuda.device(tensor.device) if tensor.device.type == "cuda" else contextlib.nullcontext()


def _launches(tensor: torch.Tensor) -> bool:
    """False only for the interpreter on fake tensors (shape propagation, e.g. opcheck): wrap_triton hands an
    interpreted kernel through unwrapped, and it would read the fake tensors' memory. On a GPU wrap_triton records
    the launch for fake tensors instead, so there it always launches."""
    return not (INTERPRETED and torch._subclasses.fake_tensor.is_fake(tensor))


def _ceil_div(a, b):
    """ceil(a / b) for the launchers' grids: triton.cdiv is a ConstexprFunction, 4-6 us a call from Python (Triton
    3.6 and 3.9), and a FlowNetC forward and backward in layout "nhwc-all" compute 26."""
    return (a + b - 1) // b


_compiled_keys = set()
LAUNCHES = LaunchCache()  # the eager launches (EAGER "direct" and "cached")


def _launch(kernel, grid, *args, **meta):
    """kernel[grid](*args, **meta) through wrap_triton, the candidates of an autotuned kernel compiled first on
    COMPILE_THREADS threads where this is a tuning key it has not seen (where the eager op launches it: under
    tracing wrap_triton only records the launch). An eager launch of an autotuned kernel goes through LAUNCHES
    where EAGER allows: the compiled kernel Triton ran for the first call of a signature, launched directly for the
    later ones, past the autotuner's and the JIT's per-call work."""
    # (autotuned kernels only: for a plain JIT kernel of a few arguments Triton's own launch costs the same,
    # 27.8 us against the cache's 27.2 for the pair copy on an H200's host, bench_triton_launch.py in v70)
    cached = (EAGER != "op" and not INTERPRETED and isinstance(kernel, triton.runtime.Autotuner)
              and not is_wrap_triton_enabled())
    if cached and LAUNCHES.launch(kernel, grid, args, meta):
        return
    if (COMPILE_THREADS > 1 and not INTERPRETED and isinstance(kernel, triton.runtime.Autotuner)
            and len(kernel.configs) > 1 and not torch.compiler.is_compiling()):
        named = dict(zip(kernel.arg_names, args), **meta)
        key = (kernel.base_fn.__name__, id(kernel), *(named.get(name) for name in kernel.keys),
               *(str(a.dtype) for a in args if isinstance(a, torch.Tensor)))
        # (the key first: is_fake takes ~10 us a tensor, and a call with a known key needs none of it)
        if key not in _compiled_keys and not any(
                isinstance(a, torch.Tensor) and torch._subclasses.fake_tensor.is_fake(a) for a in args):
            _compiled_keys.add(key)
            compile_candidates(kernel, grid, args, meta)
    compiled = wrap_triton(kernel)[grid](*args, **meta)
    if cached:
        LAUNCHES.remember(kernel, args, meta, compiled)


def compile_candidates(kernel, grid, args, meta, threads=None):
    """Compile every candidate of the autotuned `kernel` for these arguments (Triton's AsyncCompileMode over a
    thread pool: its compiles spend most of their time outside the GIL). A candidate that fails to compile is left
    to the autotuner, which reports or skips it as it would have; a Triton without AsyncCompileMode, or any other
    failure here, only costs the time and leaves the compiles to the autotuner, one at a time."""
    threads = min(threads or COMPILE_THREADS, len(kernel.configs))
    try:
        with concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix="triton-compile") as pool, \
                triton.AsyncCompileMode(pool, ignore_errors=True):
            kernel.warmup(*args, grid=grid, **meta)
    except Exception as error:  # noqa: BLE001 (any failure here leaves the same work to the autotuner)
        warnings.warn(f"correlation: compiling the {len(kernel.configs)} candidates of {kernel.base_fn.__name__} on "
                      f"{threads} threads failed ({type(error).__name__}: {error}); the autotuner compiles them "
                      f"one at a time", RuntimeWarning, stacklevel=3)


def _is_channels_last(tensor: torch.Tensor) -> bool:
    return tensor.is_contiguous(memory_format=torch.channels_last) and not tensor.is_contiguous()


_TRANSPOSE_BLOCK = 64


def _needs_tiled_copy(tensor: torch.Tensor, to_channels_last: bool) -> bool:
    """Whether _correlation_channels_last_kernel makes the copy (TRANSPOSE "tiled"): from an NCHW-contiguous tensor
    to channels-last, or from a dense channels-last one back; anything else is torch's to copy (or needs none)."""
    if TRANSPOSE == "aten":
        return False
    if to_channels_last:
        return tensor.is_contiguous() and not tensor.is_contiguous(memory_format=torch.channels_last)
    return tensor.is_contiguous(memory_format=torch.channels_last) and not tensor.is_contiguous()


def _channels_last(tensor: torch.Tensor) -> torch.Tensor:
    """The tensor in channels-last layout: itself where it already is, _correlation_channels_last_kernel's copy
    of an NCHW-contiguous one (TRANSPOSE "tiled"), torch's copy otherwise."""
    if not _needs_tiled_copy(tensor, True):
        return tensor.contiguous(memory_format=torch.channels_last)
    return _tiled_copy((tensor,), True)[0]


def _channels_first(tensor: torch.Tensor) -> torch.Tensor:
    """The NCHW-contiguous copy of a dense channels-last tensor (the outputs of layouts "nhwc-all" and "nhwc-out",
    the gradients of "nhwc-all"), or torch's copy where TRANSPOSE is "aten"."""
    if not _needs_tiled_copy(tensor, False):
        return tensor.contiguous()
    return _tiled_copy((tensor,), False)[0]


def _pair_copy(first: torch.Tensor, second: torch.Tensor, to_channels_last: bool):
    """_channels_last (or _channels_first) of two tensors of one shape, dtype and device, such as the op's inputs
    or its gradients: one launch for both where both need the tiled copy, since at small shapes each launch's host
    time is more than its GPU time."""
    if _needs_tiled_copy(first, to_channels_last) and _needs_tiled_copy(second, to_channels_last):
        return _tiled_copy((first, second), to_channels_last)
    one = _channels_last if to_channels_last else _channels_first
    return one(first), one(second)


def _tiled_copy(sources, to_channels_last: bool) -> tuple:
    """Copies of one or two same-shaped tensors that _needs_tiled_copy accepts, in one launch of
    _correlation_channels_last_kernel (or of its pair kernel): outs[k][b, j, i] = sources[k][b, i, j] for each
    image's rows x columns matrix, rows x columns being C x HW to channels-last and HW x C back (channels-last is
    an NCHW tensor of HW "channels" and C "pixels")."""
    source = sources[0]
    _, channels, height, width = source.shape
    if to_channels_last:
        outs = tuple(torch.empty_like(t, memory_format=torch.channels_last) for t in sources)
        rows, columns = channels, height * width
    else:
        outs = tuple(torch.empty(t.shape, dtype=t.dtype, device=t.device) for t in sources)
        rows, columns = height * width, channels
    if outs[0].numel() and _launches(source):
        tiles = source.shape[0] * _ceil_div(rows, _TRANSPOSE_BLOCK) * _ceil_div(columns, _TRANSPOSE_BLOCK)
        with _device_guard(source):
            if len(sources) == 1:
                _launch(_correlation_channels_last_kernel, (tiles,), source, outs[0], rows, columns,
                        BLOCK_C=_TRANSPOSE_BLOCK, BLOCK_P=_TRANSPOSE_BLOCK)
            else:
                _launch(_correlation_channels_last_pair_kernel, (tiles, 2), sources[0], outs[0], sources[1],
                        outs[1], rows, columns, BLOCK_C=_TRANSPOSE_BLOCK, BLOCK_P=_TRANSPOSE_BLOCK)
    return outs


def _geometry(params: CorrelationParams):
    k, d, s1, s2, pad = params.as_args()
    gcd = math.gcd(s1, s2)
    return dict(KSIZE=k, DISP=d, S1=s1, S2=s2, PAD=pad, R=params.radius, D=params.side), s2 // gcd, s1 // gcd


def _window_chunks(block_x: int, side: int) -> int:
    """The window chunks one tile's band meets in the window kernel (its KC, spelled the same there)."""
    return (2 * block_x - 2 + side) // block_x


def window_kernel_applies(params: CorrelationParams) -> bool:
    """Whether _correlation_forward_window_kernel computes this configuration with every candidate block shape:
    stride1 divides stride2 (tiles and window chunks advance alike) and no tile's band meets more than the four
    chunks it keeps accumulators for, at the narrowest candidate's width."""
    narrowest = min(config.kwargs["BLOCK_X"] for config in WINDOW_CANDIDATES)
    return params.stride2 % params.stride1 == 0 and _window_chunks(narrowest, params.side) <= 4


def tma_forward_applies(params: CorrelationParams, *inputs: torch.Tensor) -> bool:
    """Whether _correlation_forward_tma computes this call: a GPU with a Tensor Memory Accelerator (sm_90+; the
    interpreter emulates one), inputs that are dense channels-last images at 16-byte aligned addresses, and sizes
    where each input splits into whole residue classes (stride2 and lcm(stride1, stride2) divide H and W) of whole
    channel blocks (every candidate's BLOCK_K divides C), so that a box's zero fill falls exactly outside the image."""
    if INTERPRETED:
        capable = True
    else:
        capable = inputs[0].is_cuda and torch.cuda.get_device_capability(inputs[0].device)[0] >= 9
    _, channels, height, width = inputs[0].shape
    classes = {params.stride2, math.lcm(params.stride1, params.stride2)}
    # (the storage offset rather than data_ptr(), which fake tensors do not have: torch's allocations are aligned)
    return (capable and all(t.is_contiguous(memory_format=torch.channels_last)
                            and t.storage_offset() * t.element_size() % 16 == 0 for t in inputs)
            and all(height % s == 0 and width % s == 0 for s in classes)
            and all(channels % config.kwargs["BLOCK_K"] == 0 for config in TMA_CANDIDATES))


def _scratch(size: int, alignment: int, stream):
    """Global memory for the descriptors that Triton kernels build on the device (tl.make_tensor_descriptor)."""
    return torch.empty(size, dtype=torch.int8, device="cuda")


def _ensure_allocator():
    """Give Triton an allocator for the TMA forward's descriptors where none is set (Triton's default raises), in
    this thread's context: one the caller set is kept."""
    from triton.runtime import _allocation
    if isinstance(_allocation._allocator.get(), _allocation.NullAllocator):
        triton.set_allocator(_scratch)


def tile_grid(batch: int, out_h: int, out_w: int, step: int, block_y: int, block_x: int) -> tuple:
    """The program grid of the tiles forward kernels (flat, rows, tiles, tma): (b, row class, row tile) by
    (column class, column tile), classes mod step = stride2 / gcd(stride1, stride2)."""
    row_tiles = _ceil_div(_ceil_div(out_h, step), block_y)
    return (batch * step * row_tiles, step * _ceil_div(_ceil_div(out_w, step), block_x))


def _correlation_triton_forward(input1: torch.Tensor, input2: torch.Tensor, kernel_size: int, max_displacement: int,
                       stride1: int, stride2: int, padding: int) -> torch.Tensor:
    params = check_params(kernel_size, max_displacement, stride1, stride2, padding)
    _check_supported(input1, input2)
    batch, channels, height, width = input1.shape
    out_h, out_w = params.output_size(height, width)
    if out_h <= 0 or out_w <= 0:
        raise ValueError(f"correlation: the output would be empty ({out_h}x{out_w}) for inputs of "
                         f"{height}x{width} and {params}")
    out = input1.new_empty((batch, params.side ** 2, out_h, out_w))
    if out.numel() == 0:
        return out  # no launch with an empty grid
    geometry, step, h_step = _geometry(params)
    precision = dot_precision(input1.dtype)
    if LAYOUT != "given":
        input1, input2 = _pair_copy(input1, input2, to_channels_last=True)
    low1, low2 = input1, input2  # read only by "presplit"
    if precision == "presplit":
        (input1, low1), (input2, low2) = _split_tf32(input1), _split_tf32(input2)
    # (nhwc-all: a fresh channels-last buffer, not a copy of the empty output)
    target = (torch.empty_like(out, memory_format=torch.channels_last) if LAYOUT in ("nhwc-all", "nhwc-out")
              else out)

    def tiles(meta):  # column tiles of one class
        return _ceil_div(_ceil_div(out_w, step), meta["BLOCK_X"])

    def grid(meta):
        return tile_grid(batch, out_h, out_w, step, meta["BLOCK_Y"], meta["BLOCK_X"])

    def window_grid(meta):
        chunks = tiles(meta) + _window_chunks(meta["BLOCK_X"], params.side) - 1
        return (batch * out_h, step * chunks, _ceil_div(params.side, meta["BLOCK_P"]))

    if not _launches(input1):
        return out
    scale = 1.0 / (kernel_size ** 2 * channels)
    args = (input1, input2, low1, low2, target, scale,
            channels, height, width, out_h, out_w, *input1.stride(), *input2.stride(), *target.stride())
    with _device_guard(input1):
        if FORWARD_MODE == "windows" and window_kernel_applies(params):
            _launch(_correlation_forward_window_kernel, window_grid, *args, G=step, PRECISION=precision,
                    **geometry)
        elif FORWARD_MODE == "tma" and tma_forward_applies(params, input1, input2, low1, low2):
            if not INTERPRETED:
                _ensure_allocator()
            _launch(_correlation_forward_tma_kernel, grid, input1, input2, low1, low2, target, scale, batch,
                    channels, height, width, out_h, out_w, *target.stride(), G=step, HSTEP=h_step,
                    PRECISION=precision, STORE=1, **geometry)
        else:
            kernel = {"rows": _correlation_forward_rows_kernel, "tiles": _correlation_forward_kernel}.get(
                FORWARD_MODE, _correlation_forward_flat_kernel)
            _launch(kernel, grid, *args, G=step, HSTEP=h_step, PRECISION=precision, **geometry)
    return _channels_first(target) if target is not out else out


def _correlation_triton_backward(grad_output: torch.Tensor, input1: torch.Tensor, input2: torch.Tensor,
                                kernel_size: int, max_displacement: int, stride1: int, stride2: int,
                                padding: int) -> tuple[torch.Tensor, torch.Tensor]:
    params = check_params(kernel_size, max_displacement, stride1, stride2, padding)
    _check_supported(input1, input2)
    batch, channels, height, width = input1.shape
    out_h, out_w = params.output_size(height, width)
    expected = (batch, params.side ** 2, out_h, out_w)
    if tuple(grad_output.shape) != expected:
        raise ValueError(f"correlation: grad_output must have shape {expected}, got {tuple(grad_output.shape)}")
    # gradients in the layout of their input, as PyTorch's own operators return them
    formats = [torch.channels_last if _is_channels_last(t) else torch.contiguous_format for t in (input1, input2)]
    write_format = [torch.channels_last] * 2 if LAYOUT == "nhwc-all" else formats
    grad1 = torch.empty(input1.shape, dtype=input1.dtype, device=input1.device, memory_format=write_format[0])
    grad2 = torch.empty(input2.shape, dtype=input2.dtype, device=input2.device, memory_format=write_format[1])
    if grad1.numel() == 0:
        return grad1, grad2
    geometry, _, _ = _geometry(params)
    if LAYOUT != "given":
        grad_output = _channels_last(grad_output)
        input1, input2 = _pair_copy(input1, input2, to_channels_last=True)
    scale = 1.0 / (kernel_size ** 2 * channels)
    precision = dot_precision(input1.dtype)
    low1, low2 = input1, input2  # read only by "presplit"
    if precision == "presplit":
        # Split again rather than keep the forward's parts: at FlowNetC's batch 36 the parts of both inputs are
        # 453 MB held from forward to backward for every call, while splitting anew moves 680 MB, about 0.23 ms at
        # the H100's 3 TB/s, against a backward of several milliseconds.
        (input1, low1), (input2, low2) = _split_tf32(input1), _split_tf32(input2)

    def grid(meta):
        return (batch * height, stride2 * _ceil_div(_ceil_div(width, stride2), meta["BLOCK_X"]),
                _ceil_div(channels, meta["BLOCK_C"]))

    if not _launches(input1):
        return grad1, grad2
    with _device_guard(input1):
        _launch(_correlation_grad1_kernel, grid,
                grad_output, input2, low2, grad1, scale, channels, height, width, out_h, out_w,
                *grad_output.stride(), *input2.stride(), *grad1.stride(), PRECISION=precision, **geometry)
        _launch(_correlation_grad2_kernel, grid,
                grad_output, input1, low1, grad2, scale, channels, height, width, out_h, out_w,
                *grad_output.stride(), *input1.stride(), *grad2.stride(), PRECISION=precision, **geometry)
    if LAYOUT == "nhwc-all":
        # (a gradient whose input was channels-last stays so: _channels_first is only for the NCHW ones)
        if formats[0] == formats[1] == torch.contiguous_format:
            grad1, grad2 = _pair_copy(grad1, grad2, to_channels_last=False)
        else:
            grad1, grad2 = (_channels_first(g) if f == torch.contiguous_format else g
                            for g, f in zip((grad1, grad2), formats))
    return grad1, grad2


correlation_triton = triton_op(_FORWARD_OP, mutates_args=())(_correlation_triton_forward)
correlation_triton_backward = triton_op(_BACKWARD_OP, mutates_args=())(_correlation_triton_backward)
register_correlation_autograd(correlation_triton, correlation_triton_backward)


class CorrelationTritonFunction(torch.autograd.Function):
    """The ops' autograd for eager calls (EAGER "direct"): their bodies called as plain functions, which spares
    each call torch.library's autograd node, the dispatcher's round trips and the custom-op wrappers."""

    @staticmethod
    def forward(ctx, input1, input2, params):
        ctx.save_for_backward(input1, input2)
        ctx.params = params
        with set_wrap_triton_enabled(False):  # (the kernels launch now; no tracer records them)
            return _correlation_triton_forward(input1, input2, *params)

    @staticmethod
    def backward(ctx, grad_output):
        input1, input2 = ctx.saved_tensors
        if torch.is_grad_enabled() and any(t.requires_grad for t in (grad_output, input1, input2)):
            # (as the registered ops refuse it: a backward with create_graph=True would need the backward's own)
            raise RuntimeError("correlation: the triton backend has no second derivative (its backward is not "
                               "differentiable); use backend='torch' for higher-order gradients")
        with set_wrap_triton_enabled(False):  # (autograd's device thread: the flag is per thread)
            grad1, grad2 = _correlation_triton_backward(grad_output, input1, input2, *ctx.params)
        return grad1, grad2, None


_PLAIN_TENSORS = (torch.Tensor, torch.nn.Parameter)


def _runs_eagerly(*tensors: torch.Tensor) -> bool:
    """Whether nothing but eager autograd sees this call, so that the ops' bodies may run without the ops: not
    compiling, plain tensors (no FakeTensor, FunctionalTensor or other subclass), no dispatch mode (FakeTensorMode,
    opcheck's, FlopCounterMode) and no functorch transform (vmap, grad), all of which need the registered ops."""
    return (not torch.compiler.is_compiling()
            and all(type(t) in _PLAIN_TENSORS for t in tensors)
            and torch._C._len_torch_dispatch_stack() == 0
            and torch._C._functorch.peek_interpreter_stack() is None)


def _keep_opaque(mode, op, types, args, kwargs):
    return mode.__torch_dispatch__(op, types, args, kwargs)


if INTERPRETED:
    # triton_op decomposes the op into its kernel launches when AOTDispatcher traces it, but an interpreted kernel
    # cannot be recorded in a graph (wrap_triton passes it through); keep the op itself in the graph instead.
    from torch._subclasses.functional_tensor import FunctionalTensorMode
    for _op in (correlation_triton, correlation_triton_backward):
        _op.register_torch_dispatch(FunctionalTensorMode, _keep_opaque)


def _forward(input1: torch.Tensor, input2: torch.Tensor, params: CorrelationParams) -> torch.Tensor:
    args = params.as_args()
    if EAGER == "direct" and _runs_eagerly(input1, input2):  # (the op's body checks the inputs)
        if torch.is_grad_enabled() and (input1.requires_grad or input2.requires_grad):
            return CorrelationTritonFunction.apply(input1, input2, args)
        with set_wrap_triton_enabled(False):
            return _correlation_triton_forward(input1, input2, *args)
    _check_supported(input1, input2)  # before dispatch, so float64 gets the TypeError naming the other backends
    return torch.ops.distancenet_ops.correlation_triton(input1, input2, *args)


def _version_tuple(version: str) -> tuple:
    return tuple(int(re.match(r"\d*", part).group() or 0) for part in version.split(".")[:2])


def interpreter_incompatibility(triton_version: str, numpy_version: str):
    """Why Triton's interpreter cannot run these kernels with these versions, or None.

    Triton's interpreter before 3.7 turns a scalar kernel argument into a Python int through int() of a one-element
    array, which NumPy 2.4 refuses (TypeError: only 0-dimensional arrays can be converted to Python scalars) inside
    every loop over a runtime bound; Triton 3.7 fixed it (triton-lang/triton#9171).
    """
    if _version_tuple(triton_version) < (3, 7) and _version_tuple(numpy_version) >= (2, 4):
        return (f"Triton {triton_version}'s interpreter (TRITON_INTERPRET=1) cannot run with NumPy {numpy_version}: "
                "it converts one-element arrays to Python ints, which NumPy 2.4 refuses; install triton>=3.7 "
                "or numpy<2.4")
    return None


def _unavailable_reason():
    if INTERPRETED:
        import numpy  # the interpreter's own dependency
        return interpreter_incompatibility(triton.__version__, numpy.__version__)
    if not torch.cuda.is_available():
        return "no CUDA device is visible (TRITON_INTERPRET=1 runs it on the CPU through Triton's interpreter)"
    return None


_backends.register(_backends.Backend(
    "triton", ("cuda",), _forward, _unavailable_reason(),
    extra_device_types=("cpu",) if INTERPRETED else (),
    op=torch.ops.distancenet_ops.correlation_triton.default))
