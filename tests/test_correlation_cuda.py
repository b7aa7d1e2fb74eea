"""CUDA-only behaviour of the `cuda` backend (csrc/cuda/correlation.cu) that the generic suite does not reach:
index arithmetic past 2**31 elements, batches of many thousand blocks, the channels-last tensor-core kernels and
the NCHW FFMA ones (DISTANCENET_OPS_CUDA_LAYOUT=nchw) against float64 for every dtype and input layout, 16-bit
range and tolerance, strided grad_output, determinism and CUDA-graph capture of the backward. Everything here is
skipped without a GPU.
"""

import math
import re
import sys
from pathlib import Path

import pytest
import torch

import distancenet_ops
from distancenet_ops import _backends

import test_correlation
from test_correlation import CONFIGS, NONFINITE_BITS, loop_reference, make_inputs, tolerance_bound

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import compare_builds  # noqa: E402  (the channels-last geometries live with the build comparison)

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU"),
    pytest.mark.skipif(not _backends.get("cuda").available, reason="the cuda backend is not available"),
]

FLOWNETC = CONFIGS["flownetc"]


def corr(input1, input2, config, backend="cuda"):
    k, d, s1, s2, pad = config
    return distancenet_ops.correlation(input1, input2, kernel_size=k, max_displacement=d, stride1=s1, stride2=s2,
                                       padding=pad, backend=backend)


def grads(input1, input2, config, grad, backend="cuda"):
    a = input1.detach().requires_grad_(True)
    b = input2.detach().requires_grad_(True)
    return torch.autograd.grad(corr(a, b, config, backend), (a, b), grad)


def set_knob(monkeypatch, name, value):
    """Environment variable `name` set to `value`, or unset for None (the extension reads its knobs on every call)."""
    if value is None:
        monkeypatch.delenv(name, raising=False)
    else:
        monkeypatch.setenv(name, value)


def max_error(got, want):
    return (got.double() - want.double()).abs().max().item()


def rounding_bound(ref, dtype):
    """Twice the error of rounding the exact result once to `dtype` (the best a 16-bit kernel can do), plus eps."""
    return 2 * max_error(ref.to(dtype), ref) + torch.finfo(dtype).eps * ref.abs().max().item()


def dtype_bound(ref, dtype):
    """The error allowed against float64: float32-level (1e-5 of the largest value) for float32, the 16-bit rounding
    bound otherwise."""
    return 1e-5 * ref.abs().max().item() if dtype == torch.float32 else rounding_bound(ref, dtype)


def assert_float32_matches_float64(inputs, config):
    """Output and both gradients of float32 inputs within 1e-5 (relative to the largest value) of float64's."""
    input1, input2 = inputs
    out = corr(input1, input2, config)
    ref = corr(input1.double(), input2.double(), config)
    assert max_error(out, ref) <= 1e-5 * ref.abs().max().item()
    grad = torch.randn_like(out)
    for got, want in zip(grads(input1, input2, config, grad), grads(input1.double(), input2.double(), config,
                                                                    grad.double())):
        assert max_error(got, want) <= 1e-5 * want.abs().max().item()


@pytest.mark.parametrize("config", [FLOWNETC, (1, 4, 1, 1, 4), (1, 6, 1, 3, 2), (1, 3, 1, 1, 5)],
                         ids=["flownetc", "pwc_d4", "s2_3_pad2", "pad_gt_d"])
def test_tiled_path_matches_float64_at_feature_size(monkeypatch, config):
    """With DISTANCENET_OPS_CUDA_LAYOUT=nchw (what sm_75 runs) float32 takes the tiled FFMA kernels, float64 the
    generic ones: both must agree at C=256, 32x96."""
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_LAYOUT", "nchw")
    # float32-accurate: a sum of 256 products, no TF32 anywhere
    assert_float32_matches_float64(make_inputs((2, 256, 32, 96), torch.float32, "cuda"), config)


def test_ffma_kernels_keep_subnormal_results(monkeypatch):
    """float32 outputs below 2**-126 are subnormal, not zero: the extension is built without --use_fast_math (which
    flushes them). Inputs of size 2**-64 give products near 2**-128 and outputs near 2**-132; a flushing kernel is
    off by the whole output, a float32-accurate one within the float32 bound of the largest output."""
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_LAYOUT", "nchw")  # the FFMA kernels: tensor cores are not asked here
    inputs = tuple(t * 2.0 ** -64 for t in make_inputs((2, 256, 16, 24), torch.float32, "cuda"))
    largest = corr(*(t.double() for t in inputs), FLOWNETC).abs().max().item()
    assert 2.0 ** -134 < largest < 2.0 ** -126  # the test means something only if the exact results are subnormal
    assert_float32_matches_float64(inputs, FLOWNETC)


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
@pytest.mark.parametrize("precision", ["highest", "high"])
def test_float32_is_tf32_only_on_opt_in(monkeypatch, precision, layout):
    """float32 keeps float32 accuracy (3xTF32) by default; one TF32 product (~1e-3 relative) only after
    torch.set_float32_matmul_precision('high'), the switch that lets torch.matmul use TF32."""
    previous = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision(precision)
        monkeypatch.setenv("DISTANCENET_OPS_CUDA_LAYOUT", layout)
        input1, input2 = make_inputs((1, 256, 16, 48), torch.float32, "cuda")
        ref = corr(input1.double(), input2.double(), FLOWNETC)
        bound = 1e-5 if precision == "highest" else 1e-2
        assert max_error(corr(input1, input2, FLOWNETC), ref) <= bound * ref.abs().max().item()
    finally:
        torch.set_float32_matmul_precision(previous)


NHWC_CASES = {
    **compare_builds.CASES,
    # s2 = 8, R = 5: the forward's two stages need 240 KB of shared memory (2 x 8 classes x (2 x 16 + 4 x 40)
    # pixels x 80 B), beyond any GPU's per-block opt-in (227 KB on sm_90): the planner must refuse the tiling
    # (cudaFuncSetAttribute would fail) and the NCHW kernels take the call
    "s2_8_beyond_smem": ((1, 16, 12, 90), (1, 40, 1, 8, 40)),
    # R 13-20: the forward's band needs seven n-tiles (NT = 7, the 1x3r168 tile only); the backward's three
    # k-steps up to R = 16, four (KS = 4, the 128-channel tiles only) up to R = 24
    "r14_nt7": ((1, 32, 10, 80), (1, 28, 1, 2, 28)),
    "r20_nt7": ((1, 16, 9, 60), (1, 20, 1, 1, 20)),
    # R > 20: the forward in launches over parts of at most 41 horizontal displacements, equal to within one (R =
    # 24: 25 + 24, two of NT = 5; R = 25: 26 + 25, NT = 7 and 5; R = 45: 31 + 30 + 30, NT = 7; R = 100: 41 + 4 x 40).
    # R = 24 is the widest KS = 4 backward; past it the FFMA backward
    "r24_ks4": ((1, 16, 8, 70), (1, 24, 1, 1, 24)),
    "r25_ffma": ((1, 16, 8, 60), (1, 25, 1, 1, 25)),
    "r45_parts": ((1, 16, 6, 100), (1, 45, 1, 1, 45)),
    "r100_parts": ((1, 16, 2, 40), (1, 100, 1, 1, 100)),
    # The epilogues' 16-byte stores (RunStores): rows whole chunks in every dtype, over two x tiles whose last is 8
    # columns wide (the forward's 128-column tile at s2 = 1); and rows of 24 columns, a few chunks each, so that a
    # warp stores four (float32) or eight (16-bit) rows at once. Of the other cases' widths, W = 40, 80 and 96 are
    # whole chunks in every dtype, W = 20, 60 and 100 in float32 only, W = 50, 61, 70 and 150 in none (single
    # elements).
    "chunked_xtiles": ((1, 32, 6, 136), (1, 4, 1, 1, 4)),
    "chunked_short_rows": ((2, 16, 7, 24), (1, 3, 1, 1, 3)),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "sliced"])
@pytest.mark.parametrize("case", list(NHWC_CASES))
def test_channels_last_kernels_match_float64_and_nchw_kernels(monkeypatch, dtype, layout, case):
    """The channels-last tensor-core forward and backward (the default on sm_80+, cp.async staging) against
    float64, and the NCHW FFMA kernels (DISTANCENET_OPS_CUDA_LAYOUT=nchw, what sm_75 runs) too, for every input
    layout."""
    shape, config = NHWC_CASES[case]
    input1, input2 = make_inputs(shape, dtype, "cuda", layout)

    ref = corr(input1.double(), input2.double(), config)
    grad = torch.randn(ref.shape, device="cuda").to(dtype)
    refs = grads(input1.double(), input2.double(), config, grad.double())
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_LAYOUT", "nhwc")
    out = corr(input1, input2, config)
    got = grads(input1, input2, config, grad)
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_LAYOUT", "nchw")
    nchw = corr(input1, input2, config)
    nchw_grads = grads(input1, input2, config, grad)
    assert out.dtype == dtype and out.is_contiguous() and torch.isfinite(out).all()
    assert max_error(out, ref) <= dtype_bound(ref, dtype)
    assert max_error(nchw, ref) <= dtype_bound(ref, dtype)
    for g, n, r in zip(got, nchw_grads, refs):
        assert g.dtype == dtype and g.is_contiguous() and torch.isfinite(g).all()
        assert max_error(g, r) <= dtype_bound(r, dtype)
        assert max_error(n, r) <= dtype_bound(r, dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("case", list(NHWC_CASES))
@pytest.mark.parametrize("tile", ["1x3", "2x3", "2x2", "1x3r168", "2x3r168", "1x3s3", "1x3w", "2x3r168w"])
def test_other_forward_tiles_match_float64(monkeypatch, tile, dtype, case):
    """DISTANCENET_OPS_CUDA_FORWARD_TILE=1x3 (one output row and three displacements a block, the default where
    2x3r168w does not fit two blocks an SM), 2x3 / 2x2 (two output rows per block, three or two displacements),
    1x3r168 (the one-row tile with 168 registers), 2x3r168 and 1x3s3 (swizzled 64-byte stages: two blocks of the
    two-row tile, three stages of the one-row tile), 1x3w and 2x3r168w (the mma roles swapped) give the default
    tiling's results within the same bounds."""
    shape, config = NHWC_CASES[case]
    input1, input2 = make_inputs(shape, dtype, "cuda", "sliced")
    ref = corr(input1.double(), input2.double(), config)
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_FORWARD_TILE", tile)
    out = corr(input1, input2, config)
    assert out.dtype == dtype and out.is_contiguous() and max_error(out, ref) <= dtype_bound(ref, dtype)


def profiled_kernel_names(call):
    """The names of the CUDA kernels one call() launches, from the profiler (demangled, with their template
    arguments); call() runs once before, outside the profile, to load the module and set the kernels' attributes."""
    from torch.profiler import ProfilerActivity, profile
    call()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        call()
        torch.cuda.synchronize()
    return [event.name for event in prof.events() if event.device_type == torch.autograd.DeviceType.CUDA]


def forward_kernel_names(input1, input2, config):
    """The CUDA kernels of one forward call (the channels-last kernel's template arguments: scalar type, NT, split,
    NY, NP, MAXNREG, STAGES, PITCH, SWAP)."""
    return profiled_kernel_names(lambda: corr(input1, input2, config))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["f32", "bf16"])
def test_default_forward_tile_is_the_two_row_swapped_tile_where_two_blocks_fit(monkeypatch, dtype):
    """Unset, DISTANCENET_OPS_CUDA_FORWARD_TILE means 2x3r168w (NY 2, NP 3, 168 registers, 2 stages of 64-byte
    pixels, roles swapped) where two of its blocks fit one SM, as on sm_90 at FlowNetC (2 x 101 KB of shared
    memory, 2 x 192 threads x 168 registers), and 1x3 (NY 1, NP 3, no register cap, 80-byte pixels) elsewhere:
    sm_80 has 164 KB a SM, sm_86/89 99 KB a block."""
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_FORWARD_TILE", raising=False)
    input1, input2 = make_inputs((1, 64, 32, 96), dtype, "cuda", "channels_last")
    prop = torch.cuda.get_device_properties(input1.device)
    if prop.major not in (8, 9):
        pytest.skip(f"sm_{prop.major}{prop.minor}: the tensor-core kernels need sm_80+, and the tile this rule "
                    "gives beyond sm_90 has not been pinned down")
    names = [name for name in forward_kernel_names(input1, input2, FLOWNETC)
             if "correlation_forward_mma_nhwc" in name]
    assert len(names) == 1, names
    # sm_90 (H100 / H200): 228 KB of shared memory a SM; sm_80-89 at most 164 KB. sm_90 stages by the tensor copy
    # engine (the argument before the last, TMA, true; DISTANCENET_OPS_CUDA_FORWARD_COPY=cp.async turns it off),
    # sm_80-89 by cp.async. The last, PART, is false: the whole band in one launch
    if prop.major == 9:
        assert "2, 3, 168, 2, 64, true, true, false>" in names[0], names[0]
    else:
        assert "1, 3, 0, 2, 80, false, false, false>" in names[0], names[0]


def tensor_core_case(case, dtype):
    """NHWC_CASES[case]'s two inputs in channels-last layout and its config; skips where no tensor-core kernel runs."""
    shape, config = NHWC_CASES[case]
    if torch.cuda.get_device_properties(0).major < 8:
        pytest.skip("the tensor-core kernels need sm_80+")
    return (*make_inputs(shape, dtype, "cuda", "channels_last"), config)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["f32", "bf16"])
@pytest.mark.parametrize("case", ["r14_nt7", "r20_nt7"])
def test_wide_bands_take_the_seven_tile_forward(monkeypatch, dtype, case):
    """R 13-20 (NT = 7): the forward runs the one-row tile with room for 168 registers, and no tensor-core forward
    where the knob asks for another tile (the others are not instantiated for NT = 7, and their plans refuse it)."""
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_FORWARD_TILE", raising=False)
    input1, input2, config = tensor_core_case(case, dtype)
    names = [name for name in forward_kernel_names(input1, input2, config) if "correlation_forward_mma_nhwc" in name]
    assert len(names) == 1 and re.search(r"mma_nhwc<[^,]+, 7,", names[0]), names
    assert "1, 3, 168, 2, 80, false, false, false>" in names[0], names[0]
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_FORWARD_TILE", "2x3r168w")  # not instantiated for NT = 7
    assert not any("mma_nhwc" in name for name in forward_kernel_names(input1, input2, config))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["f32", "bf16"])
@pytest.mark.parametrize("case,band_tiles", [("r24_ks4", [5, 5]), ("r25_ffma", [7, 5]), ("r45_parts", [7, 7, 7]),
                                             ("r100_parts", [7] * 5)])
def test_bands_past_seven_tiles_run_in_parts(monkeypatch, dtype, case, band_tiles):
    """R > 20: the forward runs as launches of the 1x3r168 tile over equal parts of at most 41 horizontal
    displacements each (their n-tiles: band_tiles), in the PART instantiations (the last template argument),
    whatever tile the knob asks for."""
    input1, input2, config = tensor_core_case(case, dtype)
    for tile in (None, "2x3r168w"):
        set_knob(monkeypatch, "DISTANCENET_OPS_CUDA_FORWARD_TILE", tile)
        names = [n for n in forward_kernel_names(input1, input2, config) if "correlation_forward_mma_nhwc" in n]
        assert [int(re.search(r"mma_nhwc<[^,]+, (\d+),", name).group(1)) for name in names] == band_tiles, names
        assert all("1, 3, 168, 2, 80, false, false, true>" in name for name in names), names


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["f32", "bf16"])
@pytest.mark.parametrize("case", ["r20_nt7", "r24_ks4"])
def test_wide_bands_take_the_four_step_backward(monkeypatch, dtype, case):
    """R 17-24 (KS = 4): the backward runs the 128-channel tiles (grad1 and grad2 kernels), and the FFMA kernels
    where the knob asks for 64 channels (not instantiated for KS = 4) or R = 25. (16-bit R <= 20 runs the swapped
    backward by default: DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS=band asks for the band kernel.)"""
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_BACKWARD_CB", raising=False)
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", "band")
    input1, input2, config = tensor_core_case(case, dtype)
    names = [name for name in backward_kernel_names(input1, input2, config) if "correlation_backward_mma_nhwc" in name]
    assert len(names) == 2 and all(re.search(r"mma_nhwc<[^,]+, 4, (true|false), [^,]+, 128,", n) for n in names), names
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_CB", "64")
    assert not any("mma_nhwc" in name for name in backward_kernel_names(input1, input2, config))
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_BACKWARD_CB")
    input1, input2, config = tensor_core_case("r25_ffma", dtype)
    assert not any("mma_nhwc" in name for name in backward_kernel_names(input1, input2, config))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("case", list(NHWC_CASES))
@pytest.mark.parametrize("tile", [None, "1x3s3", "2x3r168"], ids=["default", "1x3s3", "2x3r168"])
def test_copy_engine_stages_give_cp_async_results_bit_for_bit(monkeypatch, tile, dtype, case):
    """On sm_90 the forward stages its inputs by the tensor copy engine (DISTANCENET_OPS_CUDA_FORWARD_COPY=tma, the
    default there: one box a staged row, zero-filled off the image and past the channels) or by cp.async chunks
    (DISTANCENET_OPS_CUDA_FORWARD_COPY=cp.async, what sm_80-89 run). Both stage the same bytes for the same mma,
    so the outputs must be identical, for every tile with 64-byte swizzled stages (the layout the copy engine
    writes), every case's borders, classes and channel tails, and both NCHW (the tiled copy first) and
    channels-last inputs."""
    if torch.cuda.get_device_capability()[0] < 9:
        pytest.skip("the tensor copy engine is sm_90's")
    shape, config = NHWC_CASES[case]
    set_knob(monkeypatch, "DISTANCENET_OPS_CUDA_FORWARD_TILE", tile)
    for layout in ("contiguous", "channels_last"):
        input1, input2 = make_inputs(shape, dtype, "cuda", layout)
        outputs = {}
        for copy in ("tma", "cp.async"):
            monkeypatch.setenv("DISTANCENET_OPS_CUDA_FORWARD_COPY", copy)
            outputs[copy] = corr(input1, input2, config)
        assert torch.equal(outputs["tma"], outputs["cp.async"]), (layout, max_error(outputs["tma"], outputs["cp.async"]))


def test_forward_copy_knob_picks_the_kernel(monkeypatch):
    """tma (and the knob unset) launches the copy-engine instantiation (its template argument TMA, the one before the
    last, PART, true) on sm_90, cp.async the other one; on sm_80-89 all run the cp.async one."""
    input1, input2 = make_inputs((1, 64, 32, 96), torch.float32, "cuda", "channels_last")
    sm90 = torch.cuda.get_device_capability()[0] == 9
    tile = "2, 3, 168, 2, 64, true" if sm90 else "1, 3, 0, 2, 80, false"  # the default tile (see above)
    for copy, tma in (("tma", sm90), ("cp.async", False), (None, sm90)):
        # unset: tma where the GPU has the copy engine
        set_knob(monkeypatch, "DISTANCENET_OPS_CUDA_FORWARD_COPY", copy)
        names = [name for name in forward_kernel_names(input1, input2, FLOWNETC)
                 if "correlation_forward_mma_nhwc" in name]
        assert len(names) == 1 and f"{tile}, {'true' if tma else 'false'}, false>" in names[0], (copy, names)


def test_forward_copy_knob_rejects_unknown_values(monkeypatch):
    input1, input2 = make_inputs((1, 16, 8, 12), torch.bfloat16, "cuda")
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_FORWARD_COPY", "bulk")
    with pytest.raises(RuntimeError, match="DISTANCENET_OPS_CUDA_FORWARD_COPY must be tma or cp.async, got 'bulk'"):
        corr(input1, input2, (1, 2, 1, 1, 2))


def test_forward_tile_knob_rejects_unknown_values(monkeypatch):
    input1, input2 = make_inputs((1, 16, 8, 12), torch.bfloat16, "cuda")
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_FORWARD_TILE", "3x1")
    with pytest.raises(RuntimeError, match="DISTANCENET_OPS_CUDA_FORWARD_TILE must be 1x3, 1x3r168, 2x3, 2x2, "
                                           "2x3r168, 1x3s3, 1x3w or 2x3r168w"):
        corr(input1, input2, FLOWNETC)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("case", list(NHWC_CASES))
def test_64_channel_backward_tile_matches_float64(monkeypatch, dtype, case):
    """DISTANCENET_OPS_CUDA_BACKWARD_CB=64 (64 gradient channels and two input rows per block, the earlier
    default): both gradients within the default 128-channel tile's bounds."""
    shape, config = NHWC_CASES[case]
    input1, input2 = make_inputs(shape, dtype, "cuda", "channels_last")
    grad = torch.randn(corr(input1, input2, config).shape, device="cuda").to(dtype)
    refs = grads(input1.double(), input2.double(), config, grad.double())
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_CB", "64")
    for got, ref in zip(grads(input1, input2, config, grad), refs):
        assert got.dtype == dtype and got.is_contiguous() and max_error(got, ref) <= dtype_bound(ref, dtype)


def test_backward_tile_knob_rejects_unknown_values(monkeypatch):
    input1, input2 = make_inputs((1, 16, 8, 12), torch.bfloat16, "cuda")
    grad = torch.randn(corr(input1, input2, FLOWNETC).shape, device="cuda").to(torch.bfloat16)
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_CB", "32")
    expected = "DISTANCENET_OPS_CUDA_BACKWARD_CB must be auto, 128, 64 or 256, got '32'"
    with pytest.raises(RuntimeError, match=expected):
        grads(input1, input2, FLOWNETC, grad)


def backward_kernel_names(input1, input2, config):
    """The CUDA kernels of one backward call (the channels-last kernel's template arguments: scalar type, KS, grad2,
    split, CB, NY, NG)."""
    a, b = (t.detach().requires_grad_(True) for t in (input1, input2))
    out = corr(a, b, config)
    grad = torch.ones_like(out)
    return profiled_kernel_names(lambda: torch.autograd.grad(out, (a, b), grad, retain_graph=True))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("case", list(NHWC_CASES))
def test_backward_channel_tilings_match_float64_and_each_other_bit_for_bit(monkeypatch, dtype, case):
    """DISTANCENET_OPS_CUDA_BACKWARD_GROUPS=1 / 2: the warps of a block split its 128 gradient channels one or two
    ways; DISTANCENET_OPS_CUDA_BACKWARD_CB=256: 256 channels in two groups (16-bit; float32 falls back to 128).
    Every gradient element is summed by the same mma sequence in all three, so the gradients must be identical
    bit for bit, and within the float64 bounds. (The band kernel, which 16-bit runs under
    DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS=band.)"""
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", "band")
    shape, config = NHWC_CASES[case]
    input1, input2 = make_inputs(shape, dtype, "cuda", "channels_last")
    grad = torch.randn(corr(input1, input2, config).shape, device="cuda").to(dtype)
    refs = grads(input1.double(), input2.double(), config, grad.double())
    got = {}
    for channels, groups in (("128", "1"), ("128", "2"), ("256", "auto")):
        monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_CB", channels)
        monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_GROUPS", groups)
        got[channels, groups] = grads(input1, input2, config, grad)
        for value, ref in zip(got[channels, groups], refs):
            assert value.dtype == dtype and max_error(value, ref) <= dtype_bound(ref, dtype), (channels, groups)
    for tiling in (("128", "2"), ("256", "auto")):
        for one, other in zip(got["128", "1"], got[tiling]):
            assert torch.equal(one, other), (tiling, max_error(one, other))


def nhwc_backward_kernels(input1, input2):
    return [name for name in backward_kernel_names(input1, input2, FLOWNETC) if "correlation_backward_mma_nhwc" in name]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["f32", "bf16"])
def test_default_backward_tiling_follows_the_shared_memory_rules(monkeypatch, dtype):
    """With 128 channels a block, two channel groups where one block of one group fills the SM's shared memory
    (float32 at FlowNetC on sm_90: 195 KB of the SM's 228 KB), else one (bfloat16: two blocks of 98 KB fit); 1 and
    2 force it. Unset, the channels: 256 (two groups) where C > 128 and its stages fit (16-bit), else 128; a forced
    single group keeps 128. The profiler's kernel names end in (CB, NY, NG). Batch 4: 128 blocks of 256 channels,
    more than half of any sm_90 GPU's SMs (see the next test for fewer). (The band kernel's rules: 16-bit runs it
    under DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS=band.)"""
    if torch.cuda.get_device_capability()[0] != 9:
        pytest.skip("the rules' outcomes at FlowNetC are worked out for sm_90's 228 KB of shared memory an SM")
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", "band")
    input1, input2 = make_inputs((4, 256, 32, 96), dtype, "cuda", "channels_last")
    sixteen_bit = dtype != torch.float32
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_CB", "128")
    auto = "1" if sixteen_bit else "2"
    for knob, groups in ((None, auto), ("1", "1"), ("2", "2"), ("auto", auto)):
        set_knob(monkeypatch, "DISTANCENET_OPS_CUDA_BACKWARD_GROUPS", knob)
        names = nhwc_backward_kernels(input1, input2)
        assert len(names) == 2 and all(f"128, 1, {groups}>" in name for name in names), (knob, names)
    default = "256, 1, 2>" if sixteen_bit else "128, 1, 2>"
    for channels, groups, tiling in ((None, None, default), ("auto", None, default), ("256", None, default),
                                     (None, "1", "128, 1, 1>")):
        for name, value in (("DISTANCENET_OPS_CUDA_BACKWARD_CB", channels),
                            ("DISTANCENET_OPS_CUDA_BACKWARD_GROUPS", groups)):
            set_knob(monkeypatch, name, value)
        names = nhwc_backward_kernels(input1, input2)
        assert len(names) == 2 and all(tiling in name for name in names), (channels, groups, names)
    # C = 128: one channel tile of 128 already covers it
    narrow1, narrow2 = make_inputs((4, 128, 32, 96), dtype, "cuda", "channels_last")
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_BACKWARD_GROUPS", raising=False)
    names = nhwc_backward_kernels(narrow1, narrow2)
    assert len(names) == 2 and all(f"128, 1, {auto}>" in name for name in names), names


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["f16", "bf16"])
def test_default_backward_takes_more_blocks_where_few_fill_the_gpu(monkeypatch, dtype):
    """16-bit at FlowNetC, batch 1: 256-channel blocks would number 32 (2 classes x 16 rows), leaving more than half
    the SMs idle, so the band kernel runs 128 channels in two groups (64 blocks); forcing 256 channels keeps them."""
    if torch.cuda.get_device_capability()[0] != 9:
        pytest.skip("the rules' outcomes at FlowNetC are worked out for sm_90's 228 KB of shared memory an SM")
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", "band")
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_BACKWARD_GROUPS", raising=False)
    input1, input2 = make_inputs((1, 256, 32, 96), dtype, "cuda", "channels_last")
    for channels, tiling in ((None, "128, 1, 2>"), ("auto", "128, 1, 2>"), ("256", "256, 1, 2>")):
        set_knob(monkeypatch, "DISTANCENET_OPS_CUDA_BACKWARD_CB", channels)
        names = nhwc_backward_kernels(input1, input2)
        assert len(names) == 2 and all(tiling in name for name in names), (channels, names)


def test_backward_groups_knob_rejects_unknown_values(monkeypatch):
    input1, input2 = make_inputs((1, 16, 8, 12), torch.bfloat16, "cuda")
    grad = torch.randn(corr(input1, input2, FLOWNETC).shape, device="cuda").to(torch.bfloat16)
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_GROUPS", "3")
    with pytest.raises(RuntimeError, match="DISTANCENET_OPS_CUDA_BACKWARD_GROUPS must be auto, 1 or 2, got '3'"):
        grads(input1, input2, FLOWNETC, grad)


SWAPPED_BACKWARD = "correlation_backward_swapped_nhwc"


def swapped_backward_applies(config):
    """Whether the swapped backward is built for a k = 1, s1 = 1 config: an n-tile's window of 8 + 2R units in at
    most three k-steps of 16 (R <= 20)."""
    k, d, s1, s2, pad = config
    return 8 + 2 * (d // s2) <= 48


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "sliced"])
@pytest.mark.parametrize("case", list(NHWC_CASES))
def test_swapped_backward_matches_float64_in_every_tiling(monkeypatch, dtype, layout, case):
    """The swapped backward (the other input as the A operand, the band loaded from grad_out into B fragments; the
    default): both gradients within the float64 bounds in every input layout (float32: float32-accurate, 3xTF32),
    and the same bit for bit with 128 or 256 channels a block (16-bit; float32 always takes 64) and 2 or 3 n-tiles a
    warp, since each element is summed by one thread in the same order in all of them."""
    shape, config = NHWC_CASES[case]
    input1, input2 = make_inputs(shape, dtype, "cuda", layout)
    grad = torch.randn(corr(input1, input2, config).shape, device="cuda").to(dtype)
    refs = grads(input1.double(), input2.double(), config, grad.double())
    got = {}
    for channels in ("128", "256"):
        for ntiles in ("2", "3"):
            monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_CB", channels)
            monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_NTILES", ntiles)
            got[channels, ntiles] = grads(input1, input2, config, grad)
            for value, ref in zip(got[channels, ntiles], refs):
                assert value.dtype == dtype and value.is_contiguous() and torch.isfinite(value).all()
                assert max_error(value, ref) <= dtype_bound(ref, dtype), (channels, ntiles)
    for tiling, result in got.items():
        for one, other in zip(got["128", "3"], result):
            assert torch.equal(one, other), (tiling, max_error(one, other))


@pytest.mark.parametrize("case", list(NHWC_CASES))
def test_swapped_backward_takes_the_calls_it_is_built_for(monkeypatch, case):
    """By default both gradient kernels are the swapped ones wherever R <= 20 (the band or FFMA kernels past it), in
    float32 and 16-bit; DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS=band asks for the band kernel, and so, in 16-bit, does
    the 64-channel tile (DISTANCENET_OPS_CUDA_BACKWARD_CB=64), which only the band kernel has there."""
    for name in ("DISTANCENET_OPS_CUDA_BACKWARD_CB", "DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS"):
        monkeypatch.delenv(name, raising=False)
    input1, input2, config = tensor_core_case(case, torch.bfloat16)
    wide1, wide2 = (t.float() for t in (input1, input2))
    expected = 2 if swapped_backward_applies(config) else 0
    for inputs in ((input1, input2), (wide1, wide2)):
        names = [name for name in backward_kernel_names(*inputs, config) if SWAPPED_BACKWARD in name]
        assert len(names) == expected, names
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", "band")
    for inputs in ((input1, input2), (wide1, wide2)):
        assert not any(SWAPPED_BACKWARD in kernel for kernel in backward_kernel_names(*inputs, config))
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS")
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_CB", "64")
    assert not any(SWAPPED_BACKWARD in kernel for kernel in backward_kernel_names(input1, input2, config))
    names = [name for name in backward_kernel_names(wide1, wide2, config) if SWAPPED_BACKWARD in name]
    assert len(names) == expected, names


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
def test_swapped_backward_tiling_follows_its_rules(monkeypatch, dtype):
    """16-bit: 128 channels a block unless DISTANCENET_OPS_CUDA_BACKWARD_CB=256 asks for 256; float32: 64 always.
    3 n-tiles a warp where a class row's units are a whole number of 24 (FlowNetC: 48), 2 where 16s pad it less
    (FlowNet's 48 x 64 at stride2 = 2: 32 units), unless DISTANCENET_OPS_CUDA_BACKWARD_NTILES forces it. The kernel
    names end in (CB, NNT, TMA), TMA true on sm_90 (DISTANCENET_OPS_CUDA_BACKWARD_COPY unset: the copy engine),
    false elsewhere."""
    for name in ("DISTANCENET_OPS_CUDA_BACKWARD_CB", "DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS",
                 "DISTANCENET_OPS_CUDA_BACKWARD_NTILES", "DISTANCENET_OPS_CUDA_BACKWARD_COPY"):
        monkeypatch.delenv(name, raising=False)
    block, wide_block = ("64", "64") if dtype == torch.float32 else ("128", "256")
    tma = "true" if torch.cuda.get_device_capability()[0] == 9 else "false"
    cases = {(32, 96): f"3, {tma}>", (48, 64): f"2, {tma}>"}
    for (height, width), ntiles in cases.items():
        input1, input2 = make_inputs((2, 256, height, width), dtype, "cuda", "channels_last")
        for knobs, expected in (({}, f"{block}, {ntiles}"),
                                ({"DISTANCENET_OPS_CUDA_BACKWARD_CB": "256"}, f"{wide_block}, {ntiles}"),
                                ({"DISTANCENET_OPS_CUDA_BACKWARD_NTILES": "2"}, f"{block}, 2, {tma}>"),
                                ({"DISTANCENET_OPS_CUDA_BACKWARD_NTILES": "3"}, f"{block}, 3, {tma}>")):
            for name, value in knobs.items():
                monkeypatch.setenv(name, value)
            names = [name for name in backward_kernel_names(input1, input2, FLOWNETC) if SWAPPED_BACKWARD in name]
            assert len(names) == 2 and all(expected in name for name in names), (knobs, names)
            for name in knobs:
                monkeypatch.delenv(name)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("case", list(NHWC_CASES))
def test_swapped_backward_copy_engine_gives_cp_async_gradients_bit_for_bit(monkeypatch, dtype, case):
    """On sm_90 the 16-bit swapped backward stages the other input's rows by the tensor copy engine
    (DISTANCENET_OPS_CUDA_BACKWARD_COPY=tma, the default there: boxes of 64 channels in its 128-byte swizzle,
    zero-filled off the image and past the channels, groups wholly past C not copied) or by cp.async chunks
    (DISTANCENET_OPS_CUDA_BACKWARD_COPY=cp.async); float32 stages them by cp.async either way and takes only the
    band by the copy engine. Both feed the same mma the same operands, so both gradients must be identical, for
    every case's borders, classes and channel tails, 128 or 256 channels a block (16-bit; float32 always takes 64),
    2 or 3 n-tiles a warp, NCHW (copied channels-last first) and channels-last inputs; and the copy-engine kernels
    (the last template argument true) must be the ones that ran, but at stride2 = 8: there a class row's window is
    at least 40 units (two n-tiles and two k-steps), 320 columns, past the 256 of a box, and the planner keeps
    cp.async."""
    if torch.cuda.get_device_capability()[0] < 9:
        pytest.skip("the tensor copy engine is sm_90's")
    shape, config = NHWC_CASES[case]
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", raising=False)
    for layout in ("contiguous", "channels_last"):
        input1, input2 = make_inputs(shape, dtype, "cuda", layout)
        grad = torch.randn(corr(input1, input2, config).shape, device="cuda").to(dtype)
        for channels in ("128",) if dtype == torch.float32 else ("128", "256"):
            for ntiles in ("2", "3"):
                monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_CB", channels)
                monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_NTILES", ntiles)
                results = {}
                for copy in ("tma", "cp.async"):
                    monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_COPY", copy)
                    results[copy] = grads(input1, input2, config, grad)
                for tma, plain in zip(results["tma"], results["cp.async"]):
                    assert torch.equal(tma, plain), (layout, channels, ntiles, max_error(tma, plain))
        if swapped_backward_applies(config):
            monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_COPY", "tma")
            names = [name for name in backward_kernel_names(input1, input2, config) if SWAPPED_BACKWARD in name]
            expected = rf"swapped_nhwc<[^>]*, {'true' if config[3] < 8 else 'false'}>"
            assert len(names) == 2 and all(re.search(expected, name) for name in names), names


def grad_out_layouts(shape, dtype):
    """One grad_out in the layouts a backward is sent: NCHW-contiguous; channels-last; x-contiguous slices of a wider
    tensor, one 16-byte aligned (rows whole 16 bytes where the width is) and one a column off; and expanded from one
    value, as out.sum().backward() sends it."""
    grad = torch.randn(shape, device="cuda").to(dtype)
    b, c, h, w = shape
    aligned = torch.zeros(b, c, h, w + 16, device="cuda", dtype=dtype)[..., 8:8 + w]
    offset = torch.zeros(b, c, h, w + 16, device="cuda", dtype=dtype)[..., 1:1 + w]
    aligned.copy_(grad)
    offset.copy_(grad)
    return {
        "contiguous": grad,
        "channels_last": grad.contiguous(memory_format=torch.channels_last),
        "aligned_slice": aligned,
        "offset_slice": offset,
        "expanded": torch.full((1, 1, 1, 1), 0.5, device="cuda", dtype=dtype).expand(shape),
    }


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("case", list(NHWC_CASES))
def test_copy_engine_band_gives_cp_async_gradients_for_every_grad_out_layout(monkeypatch, dtype, case):
    """The copy-engine swapped backward (sm_90) copies each walked row's band from grad_out's NCHW rows by
    the copy engine: grad_out as it is where x is contiguous and its other strides and address whole 16 bytes, else
    a copy into rows padded to 16 bytes (odd widths, channels-last, a misaligned slice, expanded). The cp.async
    kernels read a channels-last copy of it instead. Both sum the same values in the same order, so the gradients
    must be identical bit for bit, for every layout and every case's borders, classes and band widths."""
    if torch.cuda.get_device_capability()[0] < 9:
        pytest.skip("the tensor copy engine is sm_90's")
    shape, config = NHWC_CASES[case]
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", raising=False)
    input1, input2 = make_inputs(shape, dtype, "cuda", "channels_last")
    out_shape = corr(input1, input2, config).shape
    for name, grad in grad_out_layouts(out_shape, dtype).items():
        results = {}
        for copy in ("tma", "cp.async"):
            monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_COPY", copy)
            results[copy] = grads(input1, input2, config, grad)
        for tma, plain in zip(results["tma"], results["cp.async"]):
            assert torch.equal(tma, plain), (name, max_error(tma, plain))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["f32", "bf16"])
def test_copy_engine_backward_reads_an_nchw_grad_out_as_it_is(monkeypatch, dtype):
    """A backward of NCHW inputs on sm_90: the copy-engine kernels read grad_out (NCHW, rows of 96 columns) where it
    is, so the call launches the two inputs' channels-last copies and no third; the cp.async kernels read grad_out
    channels-last, which takes a third copy."""
    if torch.cuda.get_device_capability()[0] < 9:
        pytest.skip("the tensor copy engine is sm_90's")
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", raising=False)
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_TRANSPOSE", raising=False)
    input1, input2 = make_inputs((1, 64, 32, 96), dtype, "cuda", "contiguous")
    for copy, copies in (("tma", 2), ("cp.async", 3)):
        monkeypatch.setenv("DISTANCENET_OPS_CUDA_BACKWARD_COPY", copy)
        names = backward_kernel_names(input1, input2, FLOWNETC)
        assert sum("correlation_channels_last_copy" in name for name in names) == copies, (copy, names)
        assert sum(SWAPPED_BACKWARD in name for name in names) == 2, (copy, names)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
def test_backward_copy_knob_picks_the_kernel(monkeypatch, dtype):
    """tma and the knob unset launch the copy-engine instantiations of the swapped backward (the last template
    argument true) on sm_90; cp.async the cp.async ones, which sm_80-89 always run."""
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", raising=False)
    input1, input2, config = tensor_core_case("flownetc", dtype)
    copy_engine = torch.cuda.get_device_capability()[0] == 9
    for copy, tma in (("tma", copy_engine), ("cp.async", False), (None, copy_engine)):
        set_knob(monkeypatch, "DISTANCENET_OPS_CUDA_BACKWARD_COPY", copy)
        names = [name for name in backward_kernel_names(input1, input2, config) if SWAPPED_BACKWARD in name]
        expected = rf"swapped_nhwc<[^>]*, {'true' if tma else 'false'}>"
        assert len(names) == 2 and all(re.search(expected, name) for name in names), (copy, names)


@pytest.mark.parametrize("name,value,expected", [
    ("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", "rows", "must be swapped or band, got 'rows'"),
    ("DISTANCENET_OPS_CUDA_BACKWARD_NTILES", "4", "must be auto, 2 or 3, got '4'"),
    ("DISTANCENET_OPS_CUDA_BACKWARD_COPY", "bulk", "must be tma or cp.async, got 'bulk'"),
])
def test_swapped_backward_knobs_reject_unknown_values(monkeypatch, name, value, expected):
    input1, input2 = make_inputs((1, 16, 8, 12), torch.bfloat16, "cuda")
    grad = torch.randn(corr(input1, input2, FLOWNETC).shape, device="cuda").to(torch.bfloat16)
    monkeypatch.setenv(name, value)
    with pytest.raises(RuntimeError, match=f"{name} {expected}"):
        grads(input1, input2, FLOWNETC, grad)


@pytest.mark.parametrize("case", list(NHWC_CASES))
def test_mask_split_matches_float64(monkeypatch, case):
    """The default float32 split (DISTANCENET_OPS_CUDA_F32_SPLIT=mask: TF32 parts by an integer add and masks instead
    of cvt.rna; Tf32Split in correlation_mma.cuh): output and both gradients within the float32 bound, and no less
    accurate than the cvt split beyond the accumulation's own noise."""
    shape, config = NHWC_CASES[case]
    input1, input2 = make_inputs(shape, torch.float32, "cuda", "channels_last")
    grad = torch.randn(corr(input1, input2, config).shape, device="cuda")
    want = (corr(input1.double(), input2.double(), config), *grads(input1.double(), input2.double(), config,
                                                                   grad.double()))
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_F32_SPLIT", "cvt")
    converted = (corr(input1, input2, config), *grads(input1, input2, config, grad))
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_F32_SPLIT", "mask")
    masked = (corr(input1, input2, config), *grads(input1, input2, config, grad))
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_F32_SPLIT")
    default = (corr(input1, input2, config), *grads(input1, input2, config, grad))
    for got, same in zip(masked, default):
        assert torch.equal(got, same)  # the mask split is the default
    for got, cvt, ref in zip(masked, converted, want):
        scale = ref.abs().max().item()
        assert max_error(got, ref) <= 1e-5 * scale
        assert max_error(got, ref) <= 2 * max_error(cvt, ref) + 1e-7 * scale


@pytest.mark.parametrize("value", list(NONFINITE_BITS))
@pytest.mark.parametrize("which", [0, 1], ids=["in-input1", "in-input2"])
def test_mask_split_never_loses_a_nonfinite_input(monkeypatch, value, which):
    """The mask split has no Inf/NaN guard: a NaN whose mantissa is all ones carries into the sign when half a TF32
    ulp is added to its bits, and only the low part keeps it NaN. The generic suite's check, with the knob on."""
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_F32_SPLIT", "mask")
    test_correlation.test_nonfinite_input_is_never_lost("cuda", "cuda", "flownetc", value, which)


def test_split_knob_rejects_unknown_values(monkeypatch):
    input1, input2 = make_inputs((1, 16, 8, 12), torch.float32, "cuda")
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_F32_SPLIT", "round")
    with pytest.raises(RuntimeError, match="DISTANCENET_OPS_CUDA_F32_SPLIT must be mask or cvt"):
        corr(input1, input2, FLOWNETC)


def misaligned_nchw(shape, dtype, seed):
    """An NCHW-contiguous tensor one element into its storage (not 16-byte aligned)."""
    generator = torch.Generator(device="cuda").manual_seed(seed)
    storage = torch.randn(math.prod(shape) + 1, device="cuda", generator=generator).to(dtype)
    return storage[1:].view(shape)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("case", ["flownetc", "xtiles_ctail", "s2_1", "misaligned"])
def test_tiled_channels_last_copy_gives_atens_results_bit_for_bit(monkeypatch, dtype, case):
    """The tensor-core path's tiled NCHW -> channels-last copy (correlation_layout.cuh, the default) against
    ATen's (DISTANCENET_OPS_CUDA_TRANSPOSE=aten): a copy moves bits, so the output and both gradients must be
    identical, with 16-byte reads and writes (FlowNetC), single-element reads (odd pixel counts; a misaligned
    input) and single-element writes (grad_out's D*D channels)."""
    if case == "misaligned":
        shape, config = NHWC_CASES["flownetc"]
        shape = (1, *shape[1:])
        input1, input2 = misaligned_nchw(shape, dtype, 0), misaligned_nchw(shape, dtype, 1)
        assert input1.is_contiguous() and input1.data_ptr() % 16 != 0
    else:
        shape, config = NHWC_CASES[case]
        input1, input2 = make_inputs(shape, dtype, "cuda", "contiguous")
    results = {}
    for transpose in ("tiled", "aten"):
        monkeypatch.setenv("DISTANCENET_OPS_CUDA_TRANSPOSE", transpose)
        out = corr(input1, input2, config)
        grad = torch.randn(out.shape, device="cuda", generator=torch.Generator(device="cuda").manual_seed(2))
        results[transpose] = (out, *grads(input1, input2, config, grad.to(dtype)))
    for tiled, aten in zip(results["tiled"], results["aten"]):
        assert torch.equal(tiled, aten)


def test_nchw_inputs_take_the_tiled_copy_by_default(monkeypatch):
    """A forward of NCHW inputs on the tensor-core path launches the tiled copy once for each input (not ATen's
    copy kernels), unset or under DISTANCENET_OPS_CUDA_TRANSPOSE=tiled; channels-last inputs need no copy, and
    =aten (ATen's copy) launches none."""
    input1, input2 = make_inputs((1, 64, 32, 96), torch.float32, "cuda", "contiguous")
    for knob in (None, "tiled"):
        set_knob(monkeypatch, "DISTANCENET_OPS_CUDA_TRANSPOSE", knob)
        names = forward_kernel_names(input1, input2, FLOWNETC)
        assert sum("correlation_channels_last_copy" in name for name in names) == 2, (knob, names)
        assert len(names) == 3, (knob, names)  # the two copies and the correlation kernel, nothing else
    last1, last2 = (t.contiguous(memory_format=torch.channels_last) for t in (input1, input2))
    assert not any("channels_last_copy" in name for name in forward_kernel_names(last1, last2, FLOWNETC))
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_TRANSPOSE", "aten")
    assert not any("channels_last_copy" in name for name in forward_kernel_names(input1, input2, FLOWNETC))


def test_channels_off_the_16_byte_chunk_make_no_channels_last_copy(monkeypatch):
    """C=20 in bfloat16 is 40 bytes a pixel, not whole 16-byte chunks: the forward and backward take the generic
    kernels straight away, with no channels-last copy made and thrown away, and still give the right answer."""
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_TRANSPOSE", raising=False)
    input1, input2 = make_inputs((2, 20, 16, 24), torch.bfloat16, "cuda", "contiguous", requires_grad=True)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
        out = corr(input1, input2, FLOWNETC)
        out.backward(torch.ones_like(out))
        torch.cuda.synchronize()
    names = [e.name for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA]
    assert not any("channels_last_copy" in name for name in names), names
    ref = corr(input1.detach().double(), input2.detach().double(), FLOWNETC)
    assert max_error(out.detach(), ref) <= rounding_bound(ref, torch.bfloat16)


def test_transpose_knob_rejects_unknown_values(monkeypatch):
    input1, input2 = make_inputs((1, 16, 8, 12), torch.float32, "cuda")
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_TRANSPOSE", "shuffle")
    with pytest.raises(RuntimeError, match="DISTANCENET_OPS_CUDA_TRANSPOSE must be tiled or aten"):
        corr(input1, input2, FLOWNETC)


def test_misaligned_channels_last_input_falls_back(monkeypatch):
    """cp.async needs 16-byte aligned pixels: a channels-last view 2 bytes into its storage takes another path,
    forward and backward."""
    shape, config = NHWC_CASES["s2_1"]
    b, c, h, w = shape
    storage = torch.randn(b * c * h * w + 1, device="cuda").to(torch.bfloat16)
    views = [storage[1:].view(b, h, w, c).permute(0, 3, 1, 2) for _ in range(2)]
    assert views[0].is_contiguous(memory_format=torch.channels_last) and views[0].data_ptr() % 16 != 0
    input1, input2 = views[0], views[1].flip(0)
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_LAYOUT", "nhwc")
    ref = corr(input1.double(), input2.double(), config)
    assert max_error(corr(input1, input2, config), ref) <= rounding_bound(ref, torch.bfloat16)
    grad = torch.randn(ref.shape, device="cuda").to(torch.bfloat16)
    for g, r in zip(grads(input1, input2, config, grad), grads(input1.double(), input2.double(), config,
                                                               grad.double())):
        assert max_error(g, r) <= 2 * max_error(r.to(torch.bfloat16), r) + 0.01 * r.abs().max().item()


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["f16", "bf16"])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "sliced"])
def test_16bit_layouts_within_twice_torchs_own_error(dtype, layout):
    input1, input2 = make_inputs((2, 32, 12, 20), dtype, "cuda", layout)
    ref = loop_reference(input1, input2, *FLOWNETC)
    out = corr(input1, input2, FLOWNETC)
    assert out.dtype == dtype and out.is_contiguous()
    assert max_error(out, ref) <= tolerance_bound(dtype, input1, input2, FLOWNETC, ref)


def test_float16_accumulates_in_float32():
    """C=256 products of ~60*60 would overflow a float16 sum (65504); the kernels sum in float32, scale by 1/C."""
    input1, input2 = (60 * t for t in make_inputs((1, 256, 8, 24), torch.float32, "cuda"))
    input1 = input1.abs().half()
    input2 = input2.abs().half()
    out = corr(input1, input2, (1, 4, 1, 1, 4))
    ref = corr(input1.double(), input2.double(), (1, 4, 1, 1, 4))
    assert torch.isfinite(out).all()
    assert max_error(out, ref) <= 4 * torch.finfo(torch.float16).eps * ref.abs().max().item()


def test_many_blocks_large_batch():
    """Far more blocks than one grid launch covers in y/z: the kernels loop over blocks along x."""
    assert_float32_matches_float64(make_inputs((8192, 3, 6, 7), torch.float32, "cuda"), (1, 2, 1, 1, 2))


@pytest.mark.slow
def test_offsets_beyond_int32():
    """Inputs of more than 2**31 elements (bf16, ~4.3 GB each): the last rows of the last image must be right."""
    free, _ = torch.cuda.mem_get_info()
    if free < 40 * 2**30:
        pytest.skip("needs about 40 GiB of free GPU memory")
    b, c, h, w = 2, 4, 16384, 16400  # 2.15e9 elements per input
    assert b * c * h * w > 2**31
    config = (1, 1, 1, 1, 1)
    input1 = torch.randn(b, c, h, w, device="cuda", dtype=torch.bfloat16)
    input2 = torch.randn(b, c, h, w, device="cuda", dtype=torch.bfloat16)
    input1.requires_grad_(True)
    input2.requires_grad_(True)
    out = corr(input1, input2, config)
    grad = torch.randn(out.shape, device="cuda", dtype=torch.bfloat16)
    g1, g2 = torch.autograd.grad(out, (input1, input2), grad)
    # The bottom 6 rows of image 1 as a crop: its rows 1.. see the same neighbourhood as in the full image.
    crop1 = input1.detach()[1:, :, h - 6:].float()
    crop2 = input2.detach()[1:, :, h - 6:].float()
    ref = corr(crop1, crop2, config, backend="torch")
    assert max_error(out[1:, :, h - 5:], ref[:, :, 1:]) <= 1e-2 * ref.abs().max().item()
    # Gradients at the crop's rows 2..: every output touching them lies inside the crop.
    crop_grad = grad[1:, :, h - 6:].float()
    r1, r2 = grads(crop1, crop2, config, crop_grad, backend="torch")
    assert max_error(g1[1:, :, h - 4:], r1[:, :, 2:]) <= 1e-2 * r1.abs().max().item()
    assert max_error(g2[1:, :, h - 4:], r2[:, :, 2:]) <= 1e-2 * r2.abs().max().item()


def test_backward_accepts_expanded_and_strided_grad_output():
    input1, input2 = make_inputs((2, 8, 10, 14), torch.float32, "cuda")
    out = corr(input1, input2, FLOWNETC)
    expanded = torch.ones(1, 1, 1, 1, device="cuda").expand_as(out)  # what out.sum().backward() sends
    strided = torch.randn(out.shape[0], out.shape[1], out.shape[2], 2 * out.shape[3], device="cuda")[..., ::2]
    for grad in (expanded, strided):
        got = grads(input1, input2, FLOWNETC, grad)
        want = grads(input1.double(), input2.double(), FLOWNETC, grad.double())
        for g, r in zip(got, want):
            assert g.is_contiguous() and g.dtype == torch.float32
            assert max_error(g, r) <= 1e-5 * r.abs().max().item()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["f32", "bf16"])
def test_backward_bitwise_deterministic_at_feature_size(dtype):
    input1, input2 = make_inputs((4, 256, 32, 96), dtype, "cuda")
    grad = torch.randn(4, 441, 32, 96, device="cuda").to(dtype)
    first = grads(input1, input2, FLOWNETC, grad)
    second = grads(input1, input2, FLOWNETC, grad)
    for a, b in zip(first, second):
        assert torch.equal(a, b)


@pytest.mark.parametrize("patch", ["pool", "direct"])
def test_k3_s2_matches_loop(monkeypatch, patch):
    """k > 1 and stride1 > 1 by the default pooled path and by the generic kernels (DISTANCENET_OPS_CUDA_PATCH=direct;
    float64 takes them either way) against the loop of the op's formula."""
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_PATCH", patch)
    config = (3, 4, 2, 2, 4)
    for dtype in (torch.float32, torch.float64):
        input1, input2 = make_inputs((2, 5, 13, 17), dtype, "cuda")
        ref = loop_reference(input1, input2, *config)
        assert max_error(corr(input1, input2, config), ref) <= 2e-6 * ref.abs().max().item()


# (shape, config) with k > 1 or stride1 > 1. The default runs them as the k = 1, s1 = 1 correlation of the whole
# window, by the band kernels, then a k x k, stride-s1 average pool.
POOLED_CASES = {
    "flownetc_k3": ((2, 32, 20, 36), (3, 20, 1, 2, 21)),  # FlowNetC with a 3 x 3 patch
    "k3_s1_2": ((2, 32, 15, 22), (3, 4, 2, 1, 4)),
    "k1_s1_3_s2_3": ((2, 32, 17, 23), (1, 6, 3, 3, 2)),  # a plain subsample of the full-resolution products
    "k5_pad0": ((1, 24, 19, 21), (5, 3, 1, 1, 0)),  # pool windows that overlap by four
    "odd_channels": ((2, 5, 13, 17), (3, 4, 2, 2, 4)),  # C = 5: the FFMA band kernels take the k = 1 part
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("case", list(POOLED_CASES))
def test_pooled_patch_matches_float64_and_the_generic_kernels(monkeypatch, dtype, case):
    """Output and both gradients of the pooled path (the default for k > 1 or stride1 > 1) and of the generic
    kernels (DISTANCENET_OPS_CUDA_PATCH=direct) against float64, which the generic kernels compute, on sliced
    inputs: float32 within float32's bound, 16-bit within its rounding bound (each pixel's sum rounded once)."""
    shape, config = POOLED_CASES[case]
    input1, input2 = make_inputs(shape, dtype, "cuda", "sliced")
    ref = corr(input1.double(), input2.double(), config)
    grad = torch.randn(ref.shape, device="cuda").to(dtype)
    refs = grads(input1.double(), input2.double(), config, grad.double())
    results = {}
    for patch in ("pool", "direct"):
        monkeypatch.setenv("DISTANCENET_OPS_CUDA_PATCH", patch)
        results[patch] = (corr(input1, input2, config), *grads(input1, input2, config, grad))
    for patch, (out, *got) in results.items():
        assert out.dtype == dtype and out.is_contiguous() and out.shape == ref.shape, patch
        assert max_error(out, ref) <= dtype_bound(ref, dtype), patch
        for g, r in zip(got, refs):
            assert g.dtype == dtype and g.is_contiguous() and torch.isfinite(g).all(), patch
            assert max_error(g, r) <= dtype_bound(r, dtype), patch


def patch_kernels(config, shape=(1, 32, 20, 36)):
    """The band kernels and the generic kernels one forward and one backward launch, each as a list of names."""
    input1, input2 = make_inputs(shape, torch.float32, "cuda")
    forward = forward_kernel_names(input1, input2, config)
    backward = backward_kernel_names(input1, input2, config)
    def split(names):
        generic = [name for name in names if "_generic" in name]
        band = [name for name in names if "correlation_" in name and "_generic" not in name and "copy" not in name]
        return band, generic
    return split(forward), split(backward)


@pytest.mark.parametrize("patch", ["auto", "pool", "direct"])
def test_patch_knob_picks_the_kernels(monkeypatch, patch):
    """At k = 3, s1 = 1 the default (auto) and pool launch band kernels and no generic one, forward and backward;
    DISTANCENET_OPS_CUDA_PATCH=direct the generic ones (one forward, grad1 and grad2)."""
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_PATCH", patch)
    (forward_band, forward_generic), (backward_band, backward_generic) = patch_kernels(POOLED_CASES["flownetc_k3"][1])
    if patch == "direct":
        assert len(forward_generic) == 1 and not forward_band, forward_generic + forward_band
        assert len(backward_generic) == 2 and not backward_band, backward_generic + backward_band
    else:
        assert forward_band and not forward_generic, forward_generic + forward_band
        assert backward_band and not backward_generic, backward_generic + backward_band


def test_default_patch_rule_keeps_wide_strides_forward_on_the_generic_kernel(monkeypatch):
    """Unset, the forward pools only where s1 <= 2k (at k = 1, s1 = 3 the generic forward was faster in bfloat16 on
    the H100, v79); the backward pools at every s1."""
    monkeypatch.delenv("DISTANCENET_OPS_CUDA_PATCH", raising=False)
    (forward_band, forward_generic), (backward_band, backward_generic) = patch_kernels((1, 4, 3, 1, 4))
    assert len(forward_generic) == 1 and not forward_band, forward_generic + forward_band
    assert backward_band and not backward_generic, backward_generic + backward_band
    (forward_band, forward_generic), _ = patch_kernels((1, 4, 2, 1, 4))
    assert forward_band and not forward_generic, forward_generic + forward_band
    (forward_band, forward_generic), _ = patch_kernels((3, 4, 6, 1, 4))
    assert forward_band and not forward_generic, forward_generic + forward_band


def test_patch_knob_rejects_other_values(monkeypatch):
    shape, config = POOLED_CASES["k3_s1_2"]
    input1, input2 = make_inputs(shape, torch.float32, "cuda")
    monkeypatch.setenv("DISTANCENET_OPS_CUDA_PATCH", "fast")
    with pytest.raises(RuntimeError, match="DISTANCENET_OPS_CUDA_PATCH must be auto, pool or direct, got 'fast'"):
        corr(input1, input2, config)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["f32", "bf16"])
def test_pooled_backward_is_deterministic(dtype):
    """The pooled backward under torch.use_deterministic_algorithms(True): no error (ATen's average-pool backward
    is a gather), and the same bits twice."""
    shape, config = POOLED_CASES["flownetc_k3"]
    input1, input2 = make_inputs(shape, dtype, "cuda")
    grad = torch.randn_like(corr(input1, input2, config))
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        first = grads(input1, input2, config, grad)
        second = grads(input1, input2, config, grad)
    finally:
        torch.use_deterministic_algorithms(previous)
    for a, b in zip(first, second):
        assert torch.equal(a, b)


@pytest.mark.parametrize("config", [FLOWNETC, POOLED_CASES["flownetc_k3"][1]], ids=["flownetc", "k3_pooled"])
def test_backward_graph_capture(config):
    input1, input2 = make_inputs((2, 16, 16, 24), torch.float32, "cuda")
    grad = torch.randn_like(corr(input1, input2, config))
    op = torch.ops.distancenet_ops.correlation_backward
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        op(grad, input1, input2, *config)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = op(grad, input1, input2, *config)
    grad.copy_(torch.randn_like(grad))
    graph.replay()
    torch.cuda.synchronize()
    for got, want in zip(captured, op(grad, input1, input2, *config)):
        assert torch.equal(got, want)


def test_compiled_op_checks_its_own_inputs_on_cuda():
    a = torch.randn(1, 3, 8, 8, device="cuda")
    with pytest.raises(RuntimeError, match="same shape"):
        torch.ops.distancenet_ops.correlation(a, a[:, :, :7], 1, 2, 1, 1, 2)
    with pytest.raises(RuntimeError, match="kernel_size"):
        torch.ops.distancenet_ops.correlation(a, a, 2, 2, 1, 1, 2)
    out = torch.ops.distancenet_ops.correlation(a, a, 1, 2, 1, 1, 2)
    with pytest.raises(RuntimeError, match="grad_output must have shape"):
        torch.ops.distancenet_ops.correlation_backward(out[:, :, :5], a, a, 1, 2, 1, 1, 2)
