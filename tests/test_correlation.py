"""distancenet_ops.correlation against a plain loop over the formula, for every available backend.

Every test runs for each backend that is available on each device present (CPU always; CUDA tests run only with
a GPU). With TRITON_INTERPRET=1 the `triton` backend runs here on the CPU through Triton's interpreter; it is slow
there, so the largest cases skip it.
"""

import math
import os
import random

import pytest
import torch
import torch.nn.functional as F

import distancenet_ops
from distancenet_ops import _backends

INTERPRETED = os.environ.get("TRITON_INTERPRET") == "1"
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
CASES = [  # (backend, device) pairs that can run here
    pytest.param(name, device, id=f"{name}-{device}",
                 marks=[pytest.mark.gpu] if device == "cuda" else [])
    for device in DEVICES
    for name in _backends.names()
    if _backends.get(name).available and _backends.get(name).runs_on(device)
]
# name -> (kernel_size, max_displacement, stride1, stride2, padding)
CONFIGS = {
    "flownetc": (1, 20, 1, 2, 20),
    "k1d4s1": (1, 4, 1, 1, 4),
    "k3d3s2": (3, 3, 2, 1, 3),
    "d0": (1, 0, 1, 1, 0),
    "k3d4s2pad0": (3, 4, 2, 2, 0),
    "k1d6s3s3pad2": (1, 6, 3, 3, 2),
}


def loop_reference(input1, input2, kernel_size, max_displacement, stride1, stride2, padding, dtype=torch.float64):
    """The op's formula, one (p, o, j, i) slice at a time, computed in `dtype` (float64 unless asked)."""
    k, d, s1, s2, pad = kernel_size, max_displacement, stride1, stride2, padding
    f1 = F.pad(input1.to(dtype), (pad,) * 4)
    f2 = F.pad(input2.to(dtype), (pad,) * 4)
    batch, channels, height, width = input1.shape
    radius = d // s2
    side = 2 * radius + 1
    out_h = -(-(height + 2 * pad - 2 * (d + (k - 1) // 2)) // s1)
    out_w = -(-(width + 2 * pad - 2 * (d + (k - 1) // 2)) // s1)
    out = torch.zeros(batch, side * side, out_h, out_w, dtype=dtype, device=input1.device)
    for p in range(-radius, radius + 1):
        for o in range(-radius, radius + 1):
            total = 0
            for j in range(k):
                for i in range(k):
                    y0, x0 = d + j, d + i
                    a = f1[:, :, y0:y0 + (out_h - 1) * s1 + 1:s1, x0:x0 + (out_w - 1) * s1 + 1:s1]
                    y2, x2 = y0 + p * s2, x0 + o * s2
                    b = f2[:, :, y2:y2 + (out_h - 1) * s1 + 1:s1, x2:x2 + (out_w - 1) * s1 + 1:s1]
                    total = total + (a * b).sum(1)
            out[:, (p + radius) * side + (o + radius)] = total / (k * k * channels)
    return out


def odd_shape(config):
    """(2, 5, 7, 13), grown by what the padding does not cover, so that the output is never empty."""
    k, d, _, _, pad = config
    grow = 2 * max(0, d + (k - 1) // 2 - pad)
    return (2, 5, 7 + grow, 13 + grow)


def call(backend, input1, input2, config):
    k, d, s1, s2, pad = config
    return distancenet_ops.correlation(input1, input2, kernel_size=k, max_displacement=d, stride1=s1, stride2=s2,
                                       padding=pad, backend=backend)


def make_inputs(shape, dtype, device, layout="contiguous", requires_grad=False):
    """Two random inputs of `shape` in `layout`: contiguous, channels_last, or sliced out of larger tensors."""
    def one():
        if layout == "sliced":
            b, c, h, w = shape
            big = torch.randn(b + 1, c + 3, h + 2, 2 * w + 1, device=device).to(dtype)
            t = big[1:, 2:2 + c, 1:1 + h, 1::2][:, :, :, :w]
        else:
            t = torch.randn(shape, device=device).to(dtype)
            if layout == "channels_last":
                t = t.contiguous(memory_format=torch.channels_last)
        return t.requires_grad_(requires_grad)
    return one(), one()


def tolerance_bound(dtype, input1, input2, config, ref):
    """Error bound: tight for float32/64; for 16-bit, twice plain torch's own error in that dtype."""
    scale = ref.abs().max().item() + 1e-30
    if dtype == torch.float64:
        return 1e-12 * scale
    if dtype == torch.float32:
        return 2e-6 * scale
    plain = loop_reference(input1, input2, *config).to(dtype)  # output rounding alone
    lowp_products = loop_reference(input1, input2, *config, dtype=dtype)  # products and sums in the dtype
    own_error = max((plain.double() - ref).abs().max().item(), (lowp_products.double() - ref).abs().max().item())
    return 2 * own_error + torch.finfo(dtype).eps * scale


def skip_unsupported(backend, dtype):
    if backend == "triton" and dtype == torch.float64:
        pytest.skip("the triton backend has no float64 (it raises, see test_triton_float64_raises)")


@pytest.mark.parametrize("backend,device", CASES)
@pytest.mark.parametrize("config_name", list(CONFIGS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16],
                         ids=["f32", "f64", "f16", "bf16"])
def test_forward_matches_loop(backend, device, config_name, dtype):
    skip_unsupported(backend, dtype)
    config = CONFIGS[config_name]
    input1, input2 = make_inputs(odd_shape(config), dtype, device)
    out = call(backend, input1, input2, config)
    ref = loop_reference(input1, input2, *config)
    assert out.shape == ref.shape and out.dtype == dtype and out.device == input1.device
    assert out.is_contiguous()
    error = (out.double() - ref).abs().max().item()
    assert error <= tolerance_bound(dtype, input1, input2, config, ref), error


@pytest.mark.parametrize("backend,device", CASES)
@pytest.mark.parametrize("layout", ["channels_last", "sliced"])
@pytest.mark.parametrize("config_name", ["flownetc", "k3d3s2"])
def test_layouts(backend, device, layout, config_name):
    config = CONFIGS[config_name]
    input1, input2 = make_inputs((2, 6, 9, 11), torch.float32, device, layout)
    ref = loop_reference(input1, input2, *config)
    out = call(backend, input1, input2, config)
    assert (out.double() - ref).abs().max().item() <= 2e-6 * ref.abs().max().item()
    # gradients through the same layout
    input1.requires_grad_(True)
    input2.requires_grad_(True)
    grad = torch.randn_like(ref)
    g1, g2 = torch.autograd.grad(call(backend, input1, input2, config), (input1, input2), grad.float())
    r1, r2 = _reference_grads(input1, input2, config, grad)
    for got, want in ((g1, r1), (g2, r2)):
        assert got.shape == want.shape
        assert (got.double() - want).abs().max().item() <= 2e-5 * want.abs().max().item()


def _reference_grads(input1, input2, config, grad):
    a = input1.detach().double().requires_grad_(True)
    b = input2.detach().double().requires_grad_(True)
    return torch.autograd.grad(loop_reference(a, b, *config), (a, b), grad.double())


@pytest.mark.parametrize("backend,device", CASES)
@pytest.mark.parametrize("config_name", list(CONFIGS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["f32", "bf16", "f16"])
def test_backward_matches_loop(backend, device, config_name, dtype):
    config = CONFIGS[config_name]
    input1, input2 = make_inputs(odd_shape(config), dtype, device, requires_grad=True)
    out = call(backend, input1, input2, config)
    grad = torch.randn(out.shape, device=device).to(dtype)
    g1, g2 = torch.autograd.grad(out, (input1, input2), grad)
    r1, r2 = _reference_grads(input1, input2, config, grad)
    for got, want in ((g1, r1), (g2, r2)):
        assert got.dtype == dtype and got.shape == want.shape
        scale = want.abs().max().item()
        # 16-bit: the gradient is rounded once to the dtype; allow a few ulps of the largest value
        bound = 2e-5 * scale if dtype == torch.float32 else 4 * torch.finfo(dtype).eps * scale
        assert (got.double() - want).abs().max().item() <= bound


def random_geometry(index):
    """Geometry `index` of a fixed random sample: config (k, d, s1, s2, padding), shape and layout, the output never
    empty. Sizes are small (Triton's interpreter runs them too) but reach past one tile of every backend."""
    rng = random.Random(index)
    k = rng.choice([1, 1, 3, 5])
    d = rng.randint(0, 7)
    s1, s2 = rng.choice([1, 1, 2, 3]), rng.choice([1, 1, 2, 3, 4])
    pad = rng.choice([d, 0, rng.randint(0, d + 2)])
    least = max(1, 2 * (d + (k - 1) // 2) - 2 * pad + 1)  # the smallest size with a non-empty output
    shape = (rng.randint(1, 2), rng.choice([1, 3, 8, 16, 17, 33]),
             least + rng.randint(0, 4), least + rng.randint(0, 24))
    return (k, d, s1, s2, pad), shape, rng.choice(["contiguous", "channels_last", "sliced"])


RANDOM_GEOMETRIES = 24
# the Triton interpreter takes seconds a case and about a minute for the largest: it runs the small ones
INTERPRETED_WORK = 3600  # k*k*B*C*H*W


def interpreted_skip(index):
    (k, *_), shape, _ = random_geometry(index)
    return k * k * math.prod(shape) > INTERPRETED_WORK


@pytest.mark.parametrize("backend,device", CASES)
@pytest.mark.parametrize("index", range(RANDOM_GEOMETRIES))
def test_random_geometries_match_the_loop(backend, device, index):
    """Forward and both gradients on geometries no one picked, against the float64 loop."""
    if INTERPRETED and backend == "triton" and device == "cpu" and interpreted_skip(index):
        pytest.skip(f"the Triton interpreter runs the geometries of at most {INTERPRETED_WORK} k*k*B*C*H*W")
    config, shape, layout = random_geometry(index)
    torch.manual_seed(index)
    input1, input2 = make_inputs(shape, torch.float32, device, layout, requires_grad=True)
    out = call(backend, input1, input2, config)
    ref = loop_reference(input1.detach(), input2.detach(), *config)
    assert out.shape == ref.shape
    assert (out.double() - ref).abs().max().item() <= 2e-6 * ref.abs().max().item(), (config, shape, layout)
    grad = torch.randn(out.shape, device=device)
    got = torch.autograd.grad(out, (input1, input2), grad)
    want = _reference_grads(input1, input2, config, grad)
    for name, g, w in zip(("grad1", "grad2"), got, want):
        assert g.shape == w.shape
        assert (g.double() - w).abs().max().item() <= 2e-5 * w.abs().max().item(), (name, config, shape, layout)


@pytest.mark.parametrize("backend,device", CASES)
@pytest.mark.parametrize("config", [(1, 2, 1, 1, 2), (1, 2, 1, 2, 2), (3, 1, 2, 1, 1), (1, 2, 2, 2, 0)],
                         ids=["k1d2", "k1d2s2", "k3d1s1_2", "k1d2s2_2pad0"])
def test_gradcheck(backend, device, config):
    skip_unsupported(backend, torch.float64)
    input1, input2 = make_inputs((1, 2, 5, 6), torch.float64, device, requires_grad=True)

    def fn(a, b):
        return call(backend, a, b, config)
    assert torch.autograd.gradcheck(fn, (input1, input2), eps=1e-6, atol=1e-7, nondet_tol=0.0)


@pytest.mark.parametrize("backend,device", CASES)
def test_opcheck(backend, device):
    op = _backends.get(backend).op
    if op is None:
        pytest.skip(f"the {backend} backend is not a custom op")
    dtype = torch.float32
    for config in [(1, 3, 1, 1, 3), (3, 2, 2, 2, 2)]:
        input1, input2 = make_inputs((2, 3, 8, 9), dtype, device, requires_grad=True)
        torch.library.opcheck(op, (input1, input2, *config))


@pytest.mark.parametrize("backend,device", CASES)
def test_torch_compile_fullgraph(backend, device):
    if INTERPRETED and backend == "triton":
        pytest.skip("torch.compile does not drive Triton's interpreter")

    class Tiny(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)
            self.corr = distancenet_ops.Correlation(max_displacement=4, stride2=2, backend=backend)

        def forward(self, a, b):
            return torch.nn.functional.leaky_relu(self.corr(self.conv(a), self.conv(b)), 0.1).sum()

    model = Tiny().to(device)
    a, b = (torch.randn(2, 3, 12, 16, device=device) for _ in range(2))
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager" if device == "cpu" else "inductor")
    eager_loss = model(a, b)
    eager_loss.backward()
    eager_grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    loss = compiled(a, b)
    loss.backward()
    assert torch.allclose(loss, eager_loss, rtol=1e-5, atol=1e-5)
    for got, want in zip([p.grad for p in model.parameters()], eager_grads):
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-5)


def nonfinite_must(input1, input2, config, grad):
    """For inputs holding NaN or Inf: which entries of the output and of both gradients (for output gradient
    `grad`, no zeros) must be non-finite, because a product of two in-image values in their sums is. (The exact op,
    the float64 loop, may have more: IEEE arithmetic also gives NaN for a non-finite value times the zero padding,
    which a kernel that skips the padding (cpu) never computes.)"""
    nonfinite1, nonfinite2 = (t.isfinite().logical_not().double() for t in (input1, input2))
    inside = torch.ones_like(nonfinite1)  # loop_reference pads it with zeros

    def sums(a, b):  # the output and both gradients of the loop at float64 inputs a, b
        a, b = a.detach().double().requires_grad_(True), b.detach().double().requires_grad_(True)
        out = loop_reference(a, b, *config)
        return (out.detach(), *torch.autograd.grad(out, (a, b), grad.abs().double()))

    from1, from2 = sums(nonfinite1, inside), sums(inside, nonfinite2)
    return from1[0] + from2[0] > 0, from2[1] > 0, from1[2] > 0  # grad1 sums grad_out times input2, grad2 input1


# float32 bit patterns: the quiet NaN, a NaN whose mantissa is all ones (adding half a TF32 ulp to its bits, as a
# float32 split into TF32 parts may, carries into the sign bit) and -Inf
NONFINITE_BITS = {"nan": 0x7FC00000, "nan-full-mantissa": 0x7FFFFFFF, "-inf": -0x00800000}


@pytest.mark.parametrize("backend,device", CASES)
@pytest.mark.parametrize("config_name", ["flownetc", "k3d3s2"])
@pytest.mark.parametrize("value", list(NONFINITE_BITS))
@pytest.mark.parametrize("which", [0, 1], ids=["in-input1", "in-input2"])
def test_nonfinite_input_is_never_lost(backend, device, config_name, value, which):
    """One NaN or Inf in an input: every output and gradient entry whose sum multiplies it by an in-image value is
    NaN or Inf, never a finite number; the forward is non-finite nowhere the exact op is finite, and accurate there.
    (Whether a non-finite value times the zero padding counts, and whether an exact ±Inf comes out as Inf or NaN,
    differ between kernels; the tensor-core backward may also spread a NaN to gradient entries the exact op keeps
    finite: README, known limitation.) 32 channels, so that CUDA runs its tensor-core kernels."""
    if INTERPRETED and backend == "triton" and (config_name, value) != ("flownetc", "nan"):
        pytest.skip("Triton's interpreter is slow and multiplies in plain float32: one case of each input is enough")
    config = CONFIGS[config_name]
    inputs = list(make_inputs((2, 32, 9, 14), torch.float32, device))
    inputs[which].view(torch.int32)[1, 3, 4, 6] = NONFINITE_BITS[value]  # the bits exactly, payload and all
    out = call(backend, *inputs, config)
    grad = torch.linspace(0.5, 1.5, out.numel(), device=out.device).view_as(out)
    must = nonfinite_must(*inputs, config, grad)
    exact = loop_reference(*inputs, *config)
    assert must[0].any() and must[1 + (1 - which)].any()
    nonfinite, finite = out.isfinite().logical_not(), exact.isfinite()
    assert not (must[0] & ~nonfinite).any(), "a NaN or Inf in an input was lost in the output"
    assert not (nonfinite & finite).any(), "non-finite output where the op is finite"
    assert (out.double()[finite] - exact[finite]).abs().max() <= 2e-6 * exact[finite].abs().max()
    a, b = (t.detach().requires_grad_(True) for t in inputs)
    got = torch.autograd.grad(call(backend, a, b, config), (a, b), grad)
    for name, got_grad, must_grad in zip(("grad1", "grad2"), got, must[1:]):
        assert not (must_grad & got_grad.isfinite()).any(), f"a NaN or Inf in an input was lost in {name}"


@pytest.mark.parametrize("backend,device", CASES)
def test_empty_batch(backend, device):
    input1, input2 = make_inputs((0, 4, 9, 10), torch.float32, device, requires_grad=True)
    out = call(backend, input1, input2, CONFIGS["k1d4s1"])
    assert out.shape == (0, 81, 9, 10)
    out.sum().backward()
    assert input1.grad.shape == input1.shape and input2.grad.shape == input2.shape


@pytest.mark.parametrize("backend,device", CASES)
def test_backward_is_deterministic(backend, device):
    input1, input2 = make_inputs((2, 16, 12, 20), torch.float32, device, requires_grad=True)
    out = call(backend, input1, input2, CONFIGS["flownetc"])
    grad = torch.randn_like(out)
    first = torch.autograd.grad(out, (input1, input2), grad, retain_graph=True)
    second = torch.autograd.grad(out, (input1, input2), grad)
    for a, b in zip(first, second):
        assert torch.equal(a, b)


@pytest.mark.parametrize("backend,device", CASES)
def test_flownetc_feature_size(backend, device):
    if INTERPRETED and backend == "triton":
        pytest.skip("too large for Triton's interpreter")
    # DistanceNet's correlation input: C=256 at 32x96 (batch 1, a few channels suffice for the indexing)
    input1, input2 = make_inputs((1, 24, 32, 96), torch.float32, device)
    out = call(backend, input1, input2, CONFIGS["flownetc"])
    ref = distancenet_ops.correlation(input1.double(), input2.double(), backend="torch")
    assert out.shape == (1, 441, 32, 96)
    assert (out.double() - ref).abs().max().item() <= 2e-6 * ref.abs().max().item()


# ---- bad input: a clear Python exception naming the argument, never a crash ------------------------------------

BAD_INPUTS = [
    ("different shapes", dict(shape2=(1, 3, 8, 9)), ValueError, "same shape"),
    ("not 4-D", dict(shape1=(3, 8, 8), shape2=(3, 8, 8)), ValueError, "4-D"),
    ("integer dtype", dict(dtype=torch.int32), TypeError, "float16, bfloat16, float32 or float64"),
    ("different dtypes", dict(dtype2=torch.float64), TypeError, "same dtype"),
    ("even kernel_size", dict(kernel_size=2), ValueError, "kernel_size must be odd"),
    ("zero kernel_size", dict(kernel_size=0), ValueError, "kernel_size"),
    ("zero stride1", dict(stride1=0), ValueError, "stride1 must be positive"),
    ("negative stride2", dict(stride2=-1), ValueError, "stride2 must be positive"),
    ("negative displacement", dict(max_displacement=-1), ValueError, "max_displacement must be non-negative"),
    ("negative padding", dict(padding=-2), ValueError, "padding must be non-negative"),
    ("float stride", dict(stride1=1.0), TypeError, "stride1 must be an int"),
    ("empty output", dict(max_displacement=6, padding=0), ValueError, "output would be empty"),
    ("zero channels", dict(shape1=(1, 0, 8, 8), shape2=(1, 0, 8, 8)), ValueError, "at least one channel"),
    ("unknown backend", dict(backend="opencl"), ValueError, "backend must be"),
    ("not a tensor", dict(first="x"), TypeError, "input1 must be a torch.Tensor"),
]


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_raises(case):
    _, spec, error, message = case
    spec = dict(spec)
    dtype = spec.pop("dtype", torch.float32)
    dtype2 = spec.pop("dtype2", dtype)
    shape1 = spec.pop("shape1", (1, 3, 8, 8))
    shape2 = spec.pop("shape2", shape1)
    make = (lambda s, t: torch.randint(0, 5, s, dtype=t)) if not dtype.is_floating_point else \
        (lambda s, t: torch.randn(s, dtype=t))
    input1 = spec.pop("first", None) or make(shape1, dtype)
    input2 = make(shape2, dtype2)
    kwargs = dict(max_displacement=2)
    kwargs.update(spec)
    with pytest.raises(error, match=message):
        distancenet_ops.correlation(input1, input2, **kwargs)


@pytest.mark.parametrize("backend,device", CASES)
def test_bad_input_raises_for_every_backend(backend, device):
    a = torch.randn(1, 3, 8, 8, device=device)
    with pytest.raises(ValueError, match="same shape"):
        distancenet_ops.correlation(a, a[:, :, :7], max_displacement=2, backend=backend)


def test_compiled_op_checks_its_own_inputs():
    """Calling torch.ops directly (skipping the Python checks) still raises instead of crashing."""
    if not _backends.get("cpu").available:
        pytest.skip("the cpu extension is not built")
    a = torch.randn(1, 3, 8, 8)
    with pytest.raises(RuntimeError, match="same shape"):
        torch.ops.distancenet_ops.correlation(a, a[:, :, :7], 1, 2, 1, 1, 2)
    with pytest.raises(RuntimeError, match="kernel_size"):
        torch.ops.distancenet_ops.correlation(a, a, 2, 2, 1, 1, 2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_device_mismatch_raises():
    with pytest.raises(ValueError, match="same device"):
        distancenet_ops.correlation(torch.randn(1, 3, 8, 8), torch.randn(1, 3, 8, 8, device="cuda"))


def test_explicit_unavailable_backend_raises_with_reason():
    for name, status in distancenet_ops.available_backends().items():
        if not status["available"]:
            with pytest.raises(RuntimeError, match="not available"):
                distancenet_ops.correlation(torch.randn(1, 2, 6, 6), torch.randn(1, 2, 6, 6),
                                            max_displacement=1, backend=name)


def test_environment_overrides_auto(monkeypatch):
    monkeypatch.setenv(_backends.ENV_VAR, "torch")
    assert _backends.resolve("auto", "cpu").name == "torch"
    monkeypatch.setenv(_backends.ENV_VAR, "no-such-backend")
    with pytest.raises(ValueError, match="backend must be"):
        _backends.resolve("auto", "cpu")


def test_auto_prefers_compiled_backend_on_cpu():
    expected = "cpu" if _backends.get("cpu").available else "torch"
    if os.environ.get(_backends.ENV_VAR):
        pytest.skip("DISTANCENET_OPS_BACKEND is set")
    assert _backends.resolve("auto", "cpu").name == expected


def test_module_matches_function():
    module = distancenet_ops.Correlation(kernel_size=3, max_displacement=2, stride2=1)
    assert module.out_channels == 25
    a, b = torch.randn(2, 4, 9, 9), torch.randn(2, 4, 9, 9)
    assert torch.allclose(module(a, b), distancenet_ops.correlation(a, b, kernel_size=3, max_displacement=2,
                                                                    stride2=1))
    assert "max_displacement=2" in repr(module)


def test_reference_matches_spatial_correlation_sampler_mapping():
    """The docstring's mapping: the peer's unnormalised (B, P, P, H, W) volume is ours * C * k*k."""
    a, b = torch.randn(1, 4, 10, 12, dtype=torch.float64), torch.randn(1, 4, 10, 12, dtype=torch.float64)
    ours = distancenet_ops.correlation(a, b, max_displacement=4, stride2=2, backend="torch")
    # the peer computes sum_c a[y, x] * b[y + dy*2, x + dx*2] with zero outside, for dy, dx in -2..2
    padded = F.pad(b, (4, 4, 4, 4))
    peer = torch.stack([torch.stack([(a * padded[:, :, 4 + 2 * dy:14 + 2 * dy, 4 + 2 * dx:16 + 2 * dx]).sum(1)
                                     for dx in range(-2, 3)], 1) for dy in range(-2, 3)], 1)
    assert torch.allclose(ours.view(1, 5, 5, 10, 12) * 4, peer)


@pytest.mark.gpu
@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two GPUs")
@pytest.mark.parametrize("backend", ["cuda", "triton"])
def test_second_device(backend):
    if not _backends.get(backend).available:
        pytest.skip(f"{backend} unavailable")
    input1, input2 = make_inputs((2, 8, 12, 20), torch.float32, "cuda:1", requires_grad=True)
    out = call(backend, input1, input2, CONFIGS["flownetc"])
    assert out.device == input1.device
    ref = loop_reference(input1.cpu(), input2.cpu(), *CONFIGS["flownetc"])
    assert (out.cpu().double() - ref).abs().max() <= 2e-6 * ref.abs().max()
    out.sum().backward()
    assert input1.grad.device == input1.device


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("backend", ["cuda", "triton"])
def test_cuda_graph_capture_and_current_stream(backend):
    if not _backends.get(backend).available:
        pytest.skip(f"{backend} unavailable")
    input1, input2 = make_inputs((2, 16, 16, 24), torch.float32, "cuda")
    expected = call(backend, input1, input2, CONFIGS["flownetc"])
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):  # warm up on a side stream, as graph capture requires
        call(backend, input1, input2, CONFIGS["flownetc"])
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = call(backend, input1, input2, CONFIGS["flownetc"])
    input1.copy_(torch.randn_like(input1))
    graph.replay()
    torch.cuda.synchronize()
    assert torch.allclose(captured, call(backend, input1, input2, CONFIGS["flownetc"]), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(captured, expected)
