"""Behaviour of the `triton` backend that the generic suite (tests/test_correlation.py) does not cover: float64
refused with a pointer to the other backends, the dot precision choice, float32 gradients against the float64
formula (gradcheck needs float64, which this backend has not), and the autotune key staying free of image sizes.

Runs on a GPU, or on the CPU with TRITON_INTERPRET=1; the structural tests only need triton installed.
"""

import os

import pytest
import torch

import distancenet_ops
from distancenet_ops import _backends
from distancenet_ops._params import check_params
import test_correlation
from test_correlation import loop_reference, make_inputs

triton_correlation = pytest.importorskip("distancenet_ops.triton.correlation")

INTERPRETED = os.environ.get("TRITON_INTERPRET") == "1"
DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
RUNS_HERE = _backends.get("triton").available and _backends.get("triton").runs_on(DEVICE)
needs_triton_here = pytest.mark.skipif(not RUNS_HERE, reason="the triton backend cannot run here (no GPU and "
                                                             "TRITON_INTERPRET is not 1)")
KERNELS = [triton_correlation._correlation_forward_kernel, triton_correlation._correlation_grad1_kernel,
           triton_correlation._correlation_grad2_kernel]


def python_function(kernel):
    """The Python function under a kernel: autotuner -> JIT function -> the function itself."""
    function = kernel
    while hasattr(function, "fn"):
        function = function.fn
    return function


@pytest.fixture
def matmul_precision():
    previous = torch.get_float32_matmul_precision()
    yield torch.set_float32_matmul_precision
    torch.set_float32_matmul_precision(previous)


@pytest.fixture
def nan_outputs(monkeypatch):
    """Tensor.new_empty returns NaN-filled tensors during the test: an output element no program writes shows."""
    def new_nan(self, *size, **kwargs):
        shape = size[0] if len(size) == 1 and not isinstance(size[0], int) else size
        return torch.Tensor.new_full(self, tuple(shape), float("nan"), **kwargs)
    monkeypatch.setattr(torch.Tensor, "new_empty", new_nan)


def test_float64_raises_naming_the_other_backends():
    a = torch.randn(1, 2, 6, 6, dtype=torch.float64, device=DEVICE)
    with pytest.raises(TypeError, match=r"float64.*backend='cuda' or backend='torch'"):
        torch.ops.distancenet_ops.correlation_triton(a, a, 1, 1, 1, 1, 1)
    if RUNS_HERE:
        with pytest.raises(TypeError, match="backend='cuda' or backend='torch'"):
            distancenet_ops.correlation(a, a, max_displacement=1, backend="triton")


def test_dot_precision_follows_float32_matmul_precision(matmul_precision):
    matmul_precision("highest")
    assert triton_correlation.dot_precision(torch.float32) == "tf32x3"
    matmul_precision("high")
    assert triton_correlation.dot_precision(torch.float32) == "tf32"
    matmul_precision("medium")
    assert triton_correlation.dot_precision(torch.float32) == "tf32"
    assert triton_correlation.dot_precision(torch.float16) == "native"
    assert triton_correlation.dot_precision(torch.bfloat16) == ("upcast" if INTERPRETED else "native")


@needs_triton_here
@pytest.mark.parametrize("precision", ["highest", "high"])
def test_kernels_accept_each_precision(matmul_precision, precision):
    matmul_precision(precision)
    config = (1, 4, 1, 2, 4)
    input1, input2 = make_inputs((1, 6, 6, 9), torch.float32, DEVICE, requires_grad=True)
    out = distancenet_ops.correlation(input1, input2, kernel_size=1, max_displacement=4, stride2=2,
                                      backend="triton")
    ref = loop_reference(input1.detach(), input2.detach(), *config)
    # TF32 keeps 10 mantissa bits; 3xTF32 (and the interpreter, which computes exactly) float32-level error
    bound = (1e-2 if precision == "high" and not INTERPRETED else 2e-6) * ref.abs().max().item()
    assert (out.double() - ref).abs().max().item() <= bound
    out.sum().backward()
    assert input1.grad is not None and input2.grad is not None


# (kernel_size, max_displacement, stride1, stride2, padding): FlowNetC's shape of layer, one with more
# displacements than one GEMM covers (D = 41 > BLOCK_P and the band wider than BLOCK_N), strides that make the
# gradients skip pixels, and a patch with no padding.
GRAD_CONFIGS = {
    "flownetc": (1, 20, 1, 2, 20),
    "d40": (1, 40, 1, 2, 40),
    "k1s2s3": (1, 3, 2, 3, 3),
    "k3d2s2s1pad0": (3, 2, 2, 1, 0),
}


@needs_triton_here
@pytest.mark.parametrize("config_name", list(GRAD_CONFIGS))
def test_float32_gradients_match_float64_formula(config_name):
    """The role of gradcheck for a backend without float64: both gradients against autograd of the formula."""
    config = GRAD_CONFIGS[config_name]
    input1, input2 = float32_inputs_for(config)
    for g, w in zip(*triton_and_formula(input1, input2, config)[2:]):
        assert g.dtype == torch.float32 and g.shape == w.shape
        assert (g.double() - w).abs().max().item() <= 2e-6 * w.abs().max().item()


def float32_inputs_for(config):
    """Two sliced float32 inputs that leave a 5 x 9 output (at least) for `config`."""
    k, d, _, _, pad = config
    grow = 2 * max(0, d + (k - 1) // 2 - pad)
    return make_inputs((2, 3, 5 + grow, 9 + grow), torch.float32, DEVICE, "sliced", requires_grad=True)


def triton_and_formula(input1, input2, config):
    """(triton output, float64 formula, triton gradients, formula gradients) for one random grad_output."""
    k, d, s1, s2, pad = config
    out = distancenet_ops.correlation(input1, input2, kernel_size=k, max_displacement=d, stride1=s1, stride2=s2,
                                      padding=pad, backend="triton")
    grad = torch.randn_like(out)
    got = torch.autograd.grad(out, (input1, input2), grad)
    a = input1.detach().double().requires_grad_(True)
    b = input2.detach().double().requires_grad_(True)
    ref = loop_reference(a, b, *config)
    return out, ref, got, torch.autograd.grad(ref, (a, b), grad.double())


@needs_triton_here
@pytest.mark.parametrize("layout", ["given", "nhwc"])
@pytest.mark.parametrize("config_name", list(GRAD_CONFIGS))
def test_presplit_float32_matches_the_float64_formula(monkeypatch, config_name, layout):
    """DISTANCENET_OPS_TRITON_F32=presplit (the inputs split into TF32 high parts and rests before the kernels):
    output and both gradients at float32-level error, whatever layout the kernels are handed."""
    monkeypatch.setattr(triton_correlation, "F32_MODE", "presplit")
    monkeypatch.setattr(triton_correlation, "LAYOUT", layout)
    assert triton_correlation.dot_precision(torch.float32) == "presplit"
    config = GRAD_CONFIGS[config_name]
    input1, input2 = float32_inputs_for(config)
    out, ref, got, want = triton_and_formula(input1, input2, config)
    # 4e-6, not the in-kernel split's 2e-6: the rests are float32 values that the dots round to TF32 once more,
    # about 2^-22 of each product; over k3d2s2s1pad0's 225 gradient terms the H200 measured 2.3e-6.
    assert (out.double() - ref).abs().max().item() <= 4e-6 * ref.abs().max().item()
    for g, w in zip(got, want):
        assert (g.double() - w).abs().max().item() <= 4e-6 * w.abs().max().item()


def test_split_tf32_parts_add_up_and_the_high_part_is_tf32():
    x = torch.randn(2, 5, 3, 7, device=DEVICE) * torch.logspace(-20, 20, 7, device=DEVICE)
    if not RUNS_HERE:
        pytest.skip("the split kernel needs a GPU or TRITON_INTERPRET=1")
    high, low = triton_correlation._split_tf32(x)
    assert high.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(high + low, x)  # exact: low is the float32 rest
    assert torch.equal(high.view(torch.int32) & 0x1FFF, torch.zeros_like(high, dtype=torch.int32))
    assert (low.abs() <= x.abs() * 2.0 ** -11).all()  # rounded to nearest, not truncated


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
@pytest.mark.parametrize("shape", [(2, 5, 3, 7), (3, 70, 9, 10), (1, 441, 4, 24), (2, 64, 8, 8)],
                         ids=["small", "partial_tiles", "grad_out_channels", "whole_tiles"])
def test_channels_last_copy_is_torchs(monkeypatch, shape, dtype):
    """The tiled transpose (TRANSPOSE "tiled") gives torch's channels-last copy bit for bit, across partial tiles
    of channels and pixels, a grad_out-like channel count and several images; already channels-last or sliced
    tensors are left to torch."""
    if not RUNS_HERE:
        pytest.skip("the copy kernel needs a GPU or TRITON_INTERPRET=1")
    monkeypatch.setattr(triton_correlation, "TRANSPOSE", "tiled")
    x = torch.randn(shape, device=DEVICE).to(dtype)
    copy = triton_correlation._channels_last(x)
    assert copy.is_contiguous(memory_format=torch.channels_last) and copy.shape == x.shape
    assert torch.equal(_bits(copy), _bits(x.contiguous(memory_format=torch.channels_last)))
    already = x.contiguous(memory_format=torch.channels_last)
    assert triton_correlation._channels_last(already) is already
    sliced = x[:, :, :, 1:]
    assert torch.equal(triton_correlation._channels_last(sliced), sliced)
    back = triton_correlation._channels_first(copy)
    assert back.is_contiguous() and torch.equal(_bits(back), _bits(x))


def _bits(tensor):
    """The tensor's bits as integers: a copy moves them unchanged, NaN payloads and signed zeros included."""
    return tensor.view(torch.int32 if tensor.dtype == torch.float32 else torch.int16)


@pytest.mark.parametrize("second_layout", ["nchw", "channels_last", "sliced"])
def test_pair_copy_of_the_inputs_shares_a_launch(monkeypatch, second_layout):
    """Two NCHW tensors of one shape and dtype (the op's inputs, or its gradients on the way back) share one launch
    of the copy kernel (its grid's axis 1); where one of them needs no tiled copy, each is copied on its own (or
    left as it is). Every copy is torch's bit for bit, in both directions."""
    if not RUNS_HERE:
        pytest.skip("the copy kernel needs a GPU or TRITON_INTERPRET=1")
    monkeypatch.setattr(triton_correlation, "TRANSPOSE", "tiled")
    launches = []
    copy_kernel = triton_correlation._tiled_copy
    monkeypatch.setattr(triton_correlation, "_tiled_copy",
                        lambda sources, *rest: launches.append(len(sources)) or copy_kernel(sources, *rest))
    first = torch.randn(2, 70, 5, 9, device=DEVICE)
    second = {"nchw": lambda t: t,
              "channels_last": lambda t: t.contiguous(memory_format=torch.channels_last),
              "sliced": lambda t: torch.cat([t, t], 3)[..., ::2]}[second_layout](torch.randn(2, 70, 5, 9,
                                                                                              device=DEVICE))
    copies = triton_correlation._pair_copy(first, second, to_channels_last=True)
    assert launches == ([2] if second_layout == "nchw" else [1])
    for source, copy in zip((first, second), copies):
        assert copy.is_contiguous(memory_format=torch.channels_last)
        assert torch.equal(_bits(copy), _bits(source.contiguous(memory_format=torch.channels_last)))
    launches.clear()
    backs = triton_correlation._pair_copy(*copies, to_channels_last=False)
    assert launches == [2]  # both copies are dense channels-last now
    for source, back in zip((first, second), backs):
        assert back.is_contiguous() and torch.equal(_bits(back), _bits(source.contiguous()))


@needs_triton_here
def test_tiled_transpose_passes_opcheck_and_torch_compile(monkeypatch):
    """The tiled copy's launch is inside the triton_op, so fake-tensor tracing (opcheck) and, on a GPU,
    torch.compile see it."""
    monkeypatch.setattr(triton_correlation, "TRANSPOSE", "tiled")
    for config in [(1, 3, 1, 1, 3), (3, 2, 2, 2, 2)]:
        input1, input2 = make_inputs((2, 3, 8, 9), torch.float32, DEVICE, requires_grad=True)
        torch.library.opcheck(torch.ops.distancenet_ops.correlation_triton, (input1, input2, *config))
    if not INTERPRETED:
        test_correlation.test_torch_compile_fullgraph("triton", DEVICE)


@pytest.mark.parametrize("knob,value", [("DISTANCENET_OPS_TRITON_F32", "tf32x9"),
                                        ("DISTANCENET_OPS_TRITON_FORWARD", "columns"),
                                        ("DISTANCENET_OPS_TRITON_LAYOUT", "nhcw"),
                                        ("DISTANCENET_OPS_TRITON_TRANSPOSE", "shuffle")])
def test_knob_rejects_unknown_values(knob, value):
    import subprocess
    import sys
    result = subprocess.run([sys.executable, "-c", "import distancenet_ops.triton.correlation"],
                            env={**os.environ, knob: value}, capture_output=True, text=True)
    assert result.returncode != 0 and f"{knob} must be one of" in result.stderr


@pytest.mark.parametrize("triton_version, numpy_version, refused", [
    ("3.6.0", "2.4.6", True), ("3.5.1", "2.4.0", True), ("3.6.0", "2.3.5", False), ("3.7.0", "2.4.6", False),
    ("3.9.0", "2.4.6", False), ("3.10.0+git1a2b", "3.0.0rc1", False), ("3.6.0", "2.10.0", True)])
def test_interpreter_refuses_the_triton_and_numpy_pair_that_cannot_run(triton_version, numpy_version, refused):
    reason = triton_correlation.interpreter_incompatibility(triton_version, numpy_version)
    if refused:
        assert f"Triton {triton_version}" in reason and f"NumPy {numpy_version}" in reason and "triton>=3.7" in reason
    else:
        assert reason is None


CANDIDATE_RUNS = max(len(triton_correlation.FORWARD_CANDIDATES), len(triton_correlation.BACKWARD_CANDIDATES))


@needs_triton_here
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("candidate", range(CANDIDATE_RUNS))
def test_every_autotune_candidate_gives_the_formula(monkeypatch, candidate, dtype):
    """The autotuner may pick any candidate block shape on the user's GPU, so each one runs here on its own: a shape
    with several column tiles, window chunks and a partial channel block (C = 40), at FlowNetC's geometry."""
    forward = triton_correlation.FORWARD_CANDIDATES
    backward = triton_correlation.BACKWARD_CANDIDATES
    monkeypatch.setattr(KERNELS[0], "configs", [forward[candidate % len(forward)]])
    for kernel in KERNELS[1:]:
        monkeypatch.setattr(kernel, "configs", [backward[candidate % len(backward)]])
    input1, input2 = make_inputs((1, 40, 5, 70), dtype, DEVICE, "channels_last", requires_grad=True)
    out, ref, got, want = triton_and_formula(input1, input2, GRAD_CONFIGS["flownetc"])
    # 16-bit: every output and gradient is rounded once to the input dtype (8 significant bits for bfloat16)
    relative = 2e-6 if dtype == torch.float32 else 1e-2
    assert (out.double() - ref).abs().max().item() <= relative * ref.abs().max().item()
    for g, w in zip(got, want):
        assert g.dtype == dtype and (g.double() - w).abs().max().item() <= relative * w.abs().max().item()


@needs_triton_here
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("block_y", [1, 4])
@pytest.mark.parametrize("config_name", list(GRAD_CONFIGS))
def test_forward_row_tiles_write_every_output_of_the_formula(monkeypatch, nan_outputs, config_name, block_y, dtype):
    """The tiles kernel with one output row a program and with row tiles of four (rows of one class mod G
    sharing their f2 rows), over several and partial row tiles of each class (11 output rows): every output
    element written once (the output starts as NaN) and equal to the formula's."""
    # (the interpreter's one GEMM for every p, as FORWARD_CANDIDATES there; on a GPU a candidate's block shape)
    blocks = dict(BLOCK_N=32, BLOCK_P=32, BLOCK_K=16) if INTERPRETED else dict(BLOCK_N=16, BLOCK_P=8, BLOCK_K=32)
    monkeypatch.setattr(KERNELS[0], "configs", [triton_correlation.triton.Config(
        dict(BLOCK_X=16, BLOCK_Y=block_y, **blocks), num_warps=4, num_stages=3)])

    k, d, s1, s2, pad = config = GRAD_CONFIGS[config_name]
    grow = 2 * max(0, d + (k - 1) // 2 - pad)
    input1, input2 = make_inputs((1, 3, 11 * s1 + grow, 20 + grow), dtype, DEVICE, "channels_last")
    out = distancenet_ops.correlation(input1, input2, kernel_size=k, max_displacement=d, stride1=s1, stride2=s2,
                                      padding=pad, backend="triton")
    ref = loop_reference(input1.double(), input2.double(), *config)
    assert out.shape[2] >= 11
    relative = 2e-6 if dtype == torch.float32 else 1e-2
    assert not out.isnan().any() and (out.double() - ref).abs().max().item() <= relative * ref.abs().max().item()


def assert_every_output_is_the_formulas(out, input1, input2, geometry, dtype):
    """No output left unwritten (the nan_outputs fixture makes it start as NaN), and every one equal to the float64
    formula's at the dtype's error (16-bit: rounded once to the input dtype, 8 significant bits for bfloat16)."""
    ref = loop_reference(input1.double(), input2.double(), *geometry)
    relative = 2e-6 if dtype == torch.float32 else 1e-2
    assert not out.isnan().any() and (out.double() - ref).abs().max().item() <= relative * ref.abs().max().item()


def assert_forward_gives_the_formula(monkeypatch, mode, kernel, config, config_name, dtype):
    """FORWARD_MODE `mode` with `kernel` tuned over `config` alone, on several row and column tiles of each class
    (11 output rows, 70 columns) and a partial channel block (C = 40): every output written (the nan_outputs
    fixture makes the output start as NaN) and equal to the formula's."""
    monkeypatch.setattr(triton_correlation, "FORWARD_MODE", mode)
    monkeypatch.setattr(kernel, "configs", [config])
    k, d, s1, s2, pad = geometry = GRAD_CONFIGS[config_name]
    input1, input2 = make_inputs((1, 40, 11 * s1, 70), dtype, DEVICE, "channels_last")
    out = distancenet_ops.correlation(input1, input2, kernel_size=k, max_displacement=d, stride1=s1, stride2=s2,
                                      padding=pad, backend="triton")
    assert_every_output_is_the_formulas(out, input1, input2, geometry, dtype)


@needs_triton_here
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("candidate", range(len(triton_correlation.ROW_CANDIDATES)))
def test_every_row_tile_candidate_gives_the_formula(monkeypatch, nan_outputs, candidate, dtype):
    """FORWARD_MODE "rows": each row-tile block shape its autotuner may pick, at FlowNetC's geometry."""
    assert_forward_gives_the_formula(monkeypatch, "rows", triton_correlation._correlation_forward_rows_kernel,
                                     triton_correlation.ROW_CANDIDATES[candidate], "flownetc", dtype)


@needs_triton_here
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("candidate", range(len(triton_correlation.FORWARD_CANDIDATES)))
def test_every_one_row_tile_candidate_gives_the_formula(monkeypatch, nan_outputs, candidate, dtype):
    """FORWARD_MODE "tiles": each one-row block shape of the nested kernel (which "rows" and the default "flat"
    also tune over), at FlowNetC's geometry."""
    assert_forward_gives_the_formula(monkeypatch, "tiles", triton_correlation._correlation_forward_kernel,
                                     triton_correlation.FORWARD_CANDIDATES[candidate], "flownetc", dtype)


@needs_triton_here
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("config_name", ["flownetc", "k1s2s3", "k3d2s2s1pad0"])
@pytest.mark.parametrize("candidate", range(len(triton_correlation.FLAT_CANDIDATES)))
def test_flat_forward_gives_the_formula(monkeypatch, nan_outputs, candidate, config_name, dtype):
    """FORWARD_MODE "flat" (the default): the flattened loop with each block shape it tunes over, where a GEMM
    ends at the last channel block of its last patch offset (k = 3: nine a GEMM; strides 2 and 3: h = 2, g = 3)."""
    assert_forward_gives_the_formula(monkeypatch, "flat", triton_correlation._correlation_forward_flat_kernel,
                                     triton_correlation.FLAT_CANDIDATES[candidate], config_name, dtype)


# (B, C, H, W) where the TMA forward applies: H and W multiples of stride2 and lcm(stride1, stride2), C two channel
# blocks of the largest BLOCK_K (the interpreter's 16, a GPU's 64), several column tiles of each class (some partial)
TMA_CHANNELS = 2 * max(config.kwargs["BLOCK_K"] for config in triton_correlation.TMA_CANDIDATES)
TMA_SHAPES = {"flownetc": (1, TMA_CHANNELS, 6, 48), "k1s2s3": (1, TMA_CHANNELS, 12, 36),
              "k3d2s2s1pad0": (1, TMA_CHANNELS, 8, 24)}


def assert_tma_forward_gives_the_formula(monkeypatch, config, config_name, dtype, f32_mode="tf32x3"):
    """FORWARD_MODE "tma" with one block shape: the TMA kernel takes the call (tma_forward_applies) with its band
    stores, every output is written (it starts as NaN) and equals the formula's, the zero padding coming from the
    boxes' fill."""
    monkeypatch.setattr(triton_correlation, "FORWARD_MODE", "tma")
    monkeypatch.setattr(triton_correlation, "F32_MODE", f32_mode)
    monkeypatch.setattr(triton_correlation._correlation_forward_tma_kernel, "configs", [config])
    k, d, s1, s2, pad = geometry = GRAD_CONFIGS[config_name]
    input1, input2 = make_inputs(TMA_SHAPES[config_name], dtype, DEVICE, "channels_last")
    assert triton_correlation.tma_forward_applies(check_params(*geometry), input1, input2)
    launched = []
    real_launch = triton_correlation._launch
    monkeypatch.setattr(triton_correlation, "_launch",
                        lambda kernel, *a, **kw: (launched.append((kernel, kw.get("STORE"))),
                                                  real_launch(kernel, *a, **kw)))
    out = distancenet_ops.correlation(input1, input2, kernel_size=k, max_displacement=d, stride1=s1, stride2=s2,
                                      padding=pad, backend="triton")
    # (the layouts' copies and presplit's split launch through _launch too)
    helpers = (triton_correlation._correlation_channels_last_kernel,
               triton_correlation._correlation_channels_last_pair_kernel, triton_correlation._split_kernel)
    assert [entry for entry in launched if entry[0] not in helpers] == [
        (triton_correlation._correlation_forward_tma_kernel, 1)]
    assert_every_output_is_the_formulas(out, input1, input2, geometry, dtype)


@needs_triton_here
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("candidate", range(len(triton_correlation.TMA_CANDIDATES)))
def test_every_tma_candidate_gives_the_formula(monkeypatch, nan_outputs, candidate, dtype):
    """FORWARD_MODE "tma": each block shape its autotuner may pick, at FlowNetC's geometry."""
    assert_tma_forward_gives_the_formula(monkeypatch, triton_correlation.TMA_CANDIDATES[candidate], "flownetc",
                                         dtype)


@needs_triton_here
@pytest.mark.parametrize("config_name,dtype,f32_mode", [("k1s2s3", torch.bfloat16, "tf32x3"),
                                                        ("k3d2s2s1pad0", torch.float32, "tf32x3"),
                                                        ("flownetc", torch.float32, "presplit")])
def test_tma_forward_gives_the_formula_for_other_geometries(monkeypatch, nan_outputs, config_name, dtype, f32_mode):
    """The TMA forward where the classes of f1 and f2 differ (stride1 2, stride2 3: boxes of every 6th f1 column
    and every 3rd f2 column, h = 2), with a 3 x 3 patch (nine box pairs a GEMM, stride1 2 over stride2 1), and
    float32 presplit (four boxes a step)."""
    config = triton_correlation.TMA_CANDIDATES[0]
    assert_tma_forward_gives_the_formula(monkeypatch, config, config_name, dtype, f32_mode)


@pytest.mark.skipif(INTERPRETED or not torch.cuda.is_available()
                    or torch.cuda.get_device_capability()[0] < 9, reason="needs a GPU with a TMA (sm_90+)")
def test_tma_forward_under_torch_compile(monkeypatch):
    """The TMA forward inside a compiled graph (inductor launches it with its own scratch for the descriptors) gives
    the eager result bit for bit, and its gradients flow."""
    monkeypatch.setattr(triton_correlation, "FORWARD_MODE", "tma")
    k, d, s1, s2, pad = GRAD_CONFIGS["flownetc"]
    input1, input2 = make_inputs((2, 128, 6, 48), torch.bfloat16, "cuda", "channels_last")
    assert triton_correlation.tma_forward_applies(check_params(k, d, s1, s2, pad), input1, input2)

    def correlate(a, b):
        return distancenet_ops.correlation(a, b, kernel_size=k, max_displacement=d, stride1=s1, stride2=s2,
                                           padding=pad, backend="triton")

    eager = correlate(input1, input2)
    a, b = (t.detach().clone().requires_grad_() for t in (input1, input2))
    compiled = torch.compile(correlate, fullgraph=True)(a, b)
    assert torch.equal(compiled, eager)
    compiled.float().square().sum().backward()
    assert a.grad is not None and b.grad is not None and a.grad.abs().sum() > 0


def test_tma_forward_applies_only_where_boxes_cover_the_image_exactly():
    """The TMA kernel's preconditions: channels-last inputs at aligned storage, stride2 and lcm(stride1, stride2)
    dividing H and W, every candidate's BLOCK_K dividing C; any other call takes the flat kernel."""
    params = check_params(*GRAD_CONFIGS["flownetc"])
    odd = check_params(*GRAD_CONFIGS["k1s2s3"])  # classes of 3 and 6

    def channels_last(*shape):
        return torch.zeros(shape).contiguous(memory_format=torch.channels_last)

    applies = triton_correlation.tma_forward_applies
    if not (triton_correlation.INTERPRETED or torch.cuda.is_available()
            and torch.cuda.get_device_capability()[0] >= 9):
        pytest.skip("tma_forward_applies is False on a device without a TMA (before sm_90)")
    device = DEVICE
    assert applies(params, channels_last(2, 64, 32, 96).to(device))
    assert not applies(params, torch.zeros(2, 64, 32, 96, device=device))  # NCHW
    assert not applies(params, channels_last(2, 40, 32, 96).to(device))  # C not a multiple of BLOCK_K
    assert not applies(params, channels_last(2, 64, 32, 95).to(device))  # W odd
    assert not applies(params, channels_last(2, 64, 31, 96).to(device))  # H odd
    assert applies(odd, channels_last(1, 64, 12, 36).to(device))
    assert not applies(odd, channels_last(1, 64, 12, 33).to(device))  # a multiple of 3, not of lcm(2, 3) = 6
    storage = torch.zeros(3 * 64 * 32 * 96, device=device)
    unaligned = storage[1:].as_strided((2, 64, 32, 96), (64 * 32 * 96, 1, 96 * 64, 64))
    assert unaligned.is_contiguous(memory_format=torch.channels_last)
    assert not applies(params, unaligned)  # a 4-byte storage offset


WINDOW_APPLIES = {"flownetc": True, "d40": True, "k1s2s3": False, "k3d2s2s1pad0": False}  # stride1 | stride2


@needs_triton_here
@pytest.mark.parametrize("dtype,f32_mode", [(torch.float32, "tf32x3"), (torch.float32, "presplit"),
                                            (torch.bfloat16, "tf32x3")], ids=["f32", "f32-presplit", "bf16"])
@pytest.mark.parametrize("config_name", list(GRAD_CONFIGS))
def test_window_forward_writes_every_output_of_the_formula(monkeypatch, nan_outputs, config_name, dtype, f32_mode):
    """FORWARD_MODE "windows": the window kernel where stride1 divides stride2 (else the tiles kernel), every output
    element written once (the output starts as NaN here) and equal to the formula's, float32 also presplit."""
    monkeypatch.setattr(triton_correlation, "FORWARD_MODE", "windows")
    monkeypatch.setattr(triton_correlation, "F32_MODE", f32_mode)
    config = GRAD_CONFIGS[config_name]
    assert triton_correlation.window_kernel_applies(check_params(*config)) == WINDOW_APPLIES[config_name]
    k, d, s1, s2, pad = config
    grow = 2 * max(0, d + (k - 1) // 2 - pad)
    # 40 columns: several tiles per column class, so that every chunk k of a tile's band is somebody's to write
    input1, input2 = make_inputs((2, 3, 5 + grow, 40 + grow), dtype, DEVICE, "sliced")
    out = distancenet_ops.correlation(input1, input2, kernel_size=k, max_displacement=d, stride1=s1, stride2=s2,
                                      padding=pad, backend="triton")
    ref = loop_reference(input1.double(), input2.double(), *config)
    relative = 2e-6 if dtype == torch.float32 else 1e-2
    assert not out.isnan().any() and (out.double() - ref).abs().max().item() <= relative * ref.abs().max().item()


@needs_triton_here
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("candidate", range(len(triton_correlation.WINDOW_CANDIDATES)))
def test_every_window_candidate_gives_the_formula(monkeypatch, candidate, dtype):
    """Each block shape the window kernel's autotuner may pick, on several tiles and window chunks and a partial
    channel block (C = 40) at FlowNetC's geometry."""
    monkeypatch.setattr(triton_correlation, "FORWARD_MODE", "windows")
    monkeypatch.setattr(triton_correlation._correlation_forward_window_kernel, "configs",
                        [triton_correlation.WINDOW_CANDIDATES[candidate]])
    input1, input2 = make_inputs((1, 40, 5, 70), dtype, DEVICE, "channels_last")
    config = GRAD_CONFIGS["flownetc"]
    out = distancenet_ops.correlation(input1, input2, kernel_size=1, max_displacement=20, stride2=2, padding=20,
                                      backend="triton")
    ref = loop_reference(input1.double(), input2.double(), *config)
    relative = 2e-6 if dtype == torch.float32 else 1e-2
    assert (out.double() - ref).abs().max().item() <= relative * ref.abs().max().item()


@needs_triton_here
@pytest.mark.parametrize("transpose", triton_correlation.TRANSPOSES)
@pytest.mark.parametrize("layout", triton_correlation.LAYOUTS)
@pytest.mark.parametrize("memory_format", ["contiguous", "channels_last"])
def test_every_layout_gives_the_formula_and_the_callers_memory_format(monkeypatch, layout, memory_format,
                                                                        transpose):
    """The wrappers may hand the kernels channels-last copies (LAYOUT, for speed; made by TRANSPOSE): same values
    either way, the output contiguous and each gradient in its input's memory format."""
    monkeypatch.setattr(triton_correlation, "LAYOUT", layout)
    monkeypatch.setattr(triton_correlation, "TRANSPOSE", transpose)
    input1, input2 = make_inputs((1, 4, 5, 9), torch.float32, DEVICE, memory_format, requires_grad=True)
    out, ref, got, want = triton_and_formula(input1, input2, GRAD_CONFIGS["flownetc"])
    assert out.is_contiguous() and (out.double() - ref).abs().max().item() <= 2e-6 * ref.abs().max().item()
    wanted_format = torch.channels_last if memory_format == "channels_last" else torch.contiguous_format
    for g, w in zip(got, want):
        assert g.is_contiguous(memory_format=wanted_format)
        assert (g.double() - w).abs().max().item() <= 2e-6 * w.abs().max().item()


@needs_triton_here
def test_backward_takes_a_broadcast_grad_output():
    """sum().backward() hands the op an expanded (stride 0) grad_output; the kernels read it through its strides."""
    input1, input2 = make_inputs((1, 4, 6, 7), torch.float32, DEVICE, requires_grad=True)
    distancenet_ops.correlation(input1, input2, max_displacement=2, stride2=1, backend="triton").sum().backward()
    a = input1.detach().double().requires_grad_(True)
    b = input2.detach().double().requires_grad_(True)
    loop_reference(a, b, 1, 2, 1, 1, 2).sum().backward()
    assert torch.allclose(input1.grad.double(), a.grad, rtol=1e-5, atol=1e-6)
    assert torch.allclose(input2.grad.double(), b.grad, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kernel", KERNELS, ids=lambda k: k.fn.__name__ if hasattr(k, "fn") else str(k))
def test_autotune_key_and_specialisation_exclude_image_size(kernel):
    """A new batch or image size must neither re-tune nor recompile: B, H, W, Ho, Wo stay out of the key, and the
    JIT does not specialise on them (only the strides keep Triton's divisibility specialisation). The dot precision
    is in the key: presplit stages twice tf32x3's bytes per tile, so it cannot reuse tf32x3's block shape."""
    assert set(kernel.keys) == {"C", "D", "KSIZE", "S1", "S2", "PRECISION"}
    jit_fn = kernel.fn
    names = set(getattr(jit_fn, "do_not_specialize", ()) or ())
    if names and not all(isinstance(n, str) for n in names):  # triton stores indices once it resolved them
        names = {jit_fn.arg_names[n] for n in names}
    if not names:
        pytest.skip("this triton version does not expose do_not_specialize")
    assert {"H", "W", "Ho", "Wo"} <= names


@needs_triton_here
def test_nhwc_all_launches_three_kernels_forward_and_five_backward(monkeypatch):
    """Layout nhwc-all on NCHW float32 inputs: the forward copies both inputs in one launch, runs its kernel and
    copies the output back (3 launches); the backward copies grad_output, then both inputs in one launch, runs the
    two gradient kernels and copies both gradients back in one (5). At small shapes each launch's host time is
    more than its GPU time (notes v3.20), so a launch more is a regression."""
    monkeypatch.setattr(triton_correlation, "LAYOUT", "nhwc-all")
    monkeypatch.setattr(triton_correlation, "TRANSPOSE", "tiled")
    monkeypatch.setattr(triton_correlation, "F32_MODE", "tf32x3")  # (presplit would add the split's launches)
    launched = []
    launch = triton_correlation._launch  # (every launch passes here, a cached one too: LAUNCHES skips wrap_triton)

    def counting(kernel, *args, **meta):
        launched.append(python_function(kernel).__name__)
        return launch(kernel, *args, **meta)

    monkeypatch.setattr(triton_correlation, "_launch", counting)
    input1, input2 = make_inputs((1, 8, 6, 7), torch.float32, DEVICE, requires_grad=True)
    with torch.no_grad():
        torch.ops.distancenet_ops.correlation_triton(input1, input2, 1, 2, 1, 1, 2)
    assert launched == ["_correlation_channels_last_pair_kernel", "_correlation_forward_flat",
                        "_correlation_channels_last_kernel"]
    grad_output = torch.ones(1, 25, 6, 7, device=DEVICE)
    launched.clear()
    torch.ops.distancenet_ops.correlation_triton_backward(grad_output, input1.detach(), input2.detach(),
                                                          1, 2, 1, 1, 2)
    assert launched == ["_correlation_channels_last_kernel", "_correlation_channels_last_pair_kernel",
                        "_correlation_grad1_kernel", "_correlation_grad2_kernel",
                        "_correlation_channels_last_pair_kernel"]


@needs_triton_here
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_each_eager_mode_gives_the_same_values_and_gradients(monkeypatch, dtype):
    """EAGER "direct" (CorrelationTritonFunction over the ops' bodies), "cached" and "op" (the registered ops and
    torch.library's autograd) run the same kernels: the same output and gradients, bit for bit; "direct" records
    its own autograd node."""
    input1, input2 = make_inputs((2, 8, 6, 9), dtype, DEVICE, requires_grad=True)
    grad = torch.randn(2, 25, 6, 9, dtype=dtype, device=DEVICE)
    results = {}
    for mode in triton_correlation.EAGER_MODES:
        monkeypatch.setattr(triton_correlation, "EAGER", mode)
        out = distancenet_ops.correlation(input1, input2, max_displacement=2, stride2=1, backend="triton")
        assert ("CorrelationTritonFunction" in out.grad_fn.name()) == (mode == "direct")
        results[mode] = (out, *torch.autograd.grad(out, (input1, input2), grad))
        with torch.no_grad():
            assert torch.equal(distancenet_ops.correlation(input1, input2, max_displacement=2, stride2=1,
                                                           backend="triton"), out)
    for mode in ("cached", "op"):
        for ours, theirs in zip(results["direct"], results[mode]):
            assert torch.equal(ours, theirs)
    for mode, message in (("direct", "no second derivative"), ("op", "no autograd formula")):
        monkeypatch.setattr(triton_correlation, "EAGER", mode)  # a second derivative refused, in either mode
        out = distancenet_ops.correlation(input1, input2, max_displacement=2, stride2=1, backend="triton")
        with pytest.raises(RuntimeError, match=message):
            grad1, _ = torch.autograd.grad(out, (input1, input2), grad, create_graph=True)
            grad1.sum().backward()


@needs_triton_here
def test_a_dispatch_mode_or_a_tensor_subclass_sees_the_registered_op():
    """EAGER "direct" skips the registered ops only where nothing but eager autograd watches: a TorchDispatchMode
    (here one that records what it sees) and fake tensors get the op itself."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Recording(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.seen = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.seen.append(str(func))
            return func(*args, **(kwargs or {}))

    assert triton_correlation.EAGER == "direct"
    input1, input2 = make_inputs((1, 4, 5, 6), torch.float32, DEVICE)
    with Recording() as mode:
        distancenet_ops.correlation(input1, input2, max_displacement=1, stride2=1, backend="triton")
    assert "distancenet_ops.correlation_triton.default" in mode.seen
    assert triton_correlation._runs_eagerly(input1, input2)
    with torch._subclasses.fake_tensor.FakeTensorMode() as fake_mode:
        fake1, fake2 = fake_mode.from_tensor(input1), fake_mode.from_tensor(input2)
        assert not triton_correlation._runs_eagerly(fake1, fake2)
        out = distancenet_ops.correlation(fake1, fake2, max_displacement=1, stride2=1, backend="triton")
        assert out.shape == (1, 9, 5, 6)
