"""What is specific to the `cpu` backend's C++ kernels: each ISA's code path, thread-count invariance, odd strides
of grad_output, and its own argument checks. The generic grid over configurations lives in test_correlation.py."""

import os
import subprocess
import sys
import textwrap

import pytest
import torch

import distancenet_ops
from distancenet_ops import _backends

pytestmark = pytest.mark.skipif(not _backends.get("cpu").available, reason="the cpu extension is not built")

# Run in a fresh interpreter per ISA (the kernel picks its code path once per process).
_ISA_SCRIPT = textwrap.dedent("""
    import torch, distancenet_ops
    from tests.test_correlation import loop_reference
    torch.manual_seed(0)
    # tiles with tails in x, displacements and channels (C=21 is not a whole vector); k>1 and s1 not dividing s2
    for shape, config in [((2, 21, 11, 29), (1, 6, 1, 2, 6)), ((1, 5, 12, 13), (3, 3, 2, 1, 3)),
                          ((1, 34, 9, 17), (1, 4, 1, 1, 4)), ((1, 7, 13, 17), (3, 4, 2, 2, 0))]:
        for dtype in (torch.float32, torch.float64):
            a, b = (torch.randn(shape, dtype=dtype, requires_grad=True) for _ in range(2))
            out = torch.ops.distancenet_ops.correlation(a, b, *config)
            ref_a, ref_b = (t.detach().double().requires_grad_(True) for t in (a, b))
            ref = loop_reference(ref_a, ref_b, *config)
            scale = ref.abs().max().item()
            assert (out.double() - ref).abs().max().item() <= 2e-6 * scale, (shape, config, dtype)
            grad = torch.randn(ref.shape, dtype=torch.float64)
            got = torch.autograd.grad(out, (a, b), grad.to(dtype))
            want = torch.autograd.grad(ref, (ref_a, ref_b), grad)
            for g, w in zip(got, want):
                assert (g.double() - w).abs().max().item() <= 2e-5 * w.abs().max().item(), (shape, config, dtype)
    print("ok")
""")


@pytest.mark.parametrize("isa", ["avx512", "avx2", "baseline"])
def test_every_isa_code_path_matches_the_loop(isa):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, DISTANCENET_OPS_CPU_ISA=isa, OMP_NUM_THREADS="1")
    result = subprocess.run([sys.executable, "-c", _ISA_SCRIPT], cwd=root, env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr[-3000:]


def test_unknown_isa_is_a_clear_error():
    script = ("import torch, distancenet_ops\n"
              "a = torch.randn(1, 2, 6, 6)\n"
              "try:\n"
              "    torch.ops.distancenet_ops.correlation(a, a, 1, 1, 1, 1, 1)\n"
              "except RuntimeError as e:\n"
              "    print(e)\n")
    env = dict(os.environ, DISTANCENET_OPS_CPU_ISA="sse9")
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert "DISTANCENET_OPS_CPU_ISA must be avx512, avx2 or baseline, got 'sse9'" in result.stdout, result.stderr


def test_results_do_not_depend_on_the_thread_count():
    a, b = (torch.randn(2, 32, 12, 40, requires_grad=True) for _ in range(2))
    previous = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            out = distancenet_ops.correlation(a, b, backend="cpu")
            results.append((out, *torch.autograd.grad(out, (a, b), torch.ones_like(out))))
    finally:
        torch.set_num_threads(previous)
    for one, two in zip(*results):
        assert torch.equal(one, two)


def test_expanded_grad_output_and_half_precision():
    """out.sum().backward() hands the kernel a stride-0 grad_output; 16-bit inputs come back in their dtype."""
    for dtype in (torch.float32, torch.bfloat16):
        a, b = (torch.randn(1, 8, 9, 12).to(dtype).requires_grad_(True) for _ in range(2))
        out = distancenet_ops.correlation(a, b, max_displacement=4, backend="cpu")
        out.sum().backward()
        ref_a, ref_b = (t.detach().double().requires_grad_(True) for t in (a, b))
        distancenet_ops.correlation(ref_a, ref_b, max_displacement=4, backend="torch").sum().backward()
        for got, want in ((a.grad, ref_a.grad), (b.grad, ref_b.grad)):
            assert got.dtype == dtype and got.is_contiguous()
            tolerance = 2e-5 if dtype == torch.float32 else 4 * torch.finfo(dtype).eps
            assert (got.double() - want).abs().max().item() <= tolerance * want.abs().max().item()


def test_backward_checks_grad_output():
    a = torch.randn(1, 3, 8, 8)
    with pytest.raises(RuntimeError, match="grad_output must have the output's shape"):
        torch.ops.distancenet_ops.correlation_backward(torch.randn(1, 25, 8, 7), a, a, 1, 2, 1, 1, 2)
    with pytest.raises(RuntimeError, match="grad_output must have the inputs' dtype"):
        torch.ops.distancenet_ops.correlation_backward(torch.randn(1, 25, 8, 8, dtype=torch.float64), a, a,
                                                       1, 2, 1, 1, 2)


@pytest.mark.parametrize("args,message", [
    ((1, -1, 1, 1, 0), "max_displacement must be non-negative"),
    ((1, 2, 0, 1, 2), "stride1 must be positive"),
    ((1, 2, 1, 0, 2), "stride2 must be positive"),
    ((1, 2, 1, 1, -1), "padding must be non-negative"),
    ((1, 6, 1, 1, 0), "output would be empty"),
])
def test_compiled_op_checks_parameters(args, message):
    a = torch.randn(1, 3, 8, 8)
    with pytest.raises(RuntimeError, match=message):
        torch.ops.distancenet_ops.correlation(a, a, *args)


def test_autograd_runs_in_the_extension_without_python():
    """The compiled op's backward node is csrc/correlation.cpp's C++ Function, not torch.library's Python autograd
    layer (which costs more host time than a small call's kernels, notes v3.21); its gradients are the backward
    op's, and only inputs that require a gradient get one."""
    op = torch.ops.distancenet_ops.correlation
    input1 = torch.randn(2, 5, 6, 7, dtype=torch.float64, requires_grad=True)
    input2 = torch.randn(2, 5, 6, 7, dtype=torch.float64)
    out = op(input1, input2, 1, 2, 1, 1, 2)
    assert "CorrelationFunction" in out.grad_fn.name()
    grad_output = torch.randn_like(out)
    (grad1,) = torch.autograd.grad(out, (input1,), grad_output)
    want1, _ = torch.ops.distancenet_ops.correlation_backward(grad_output, input1.detach(), input2, 1, 2, 1, 1, 2)
    assert torch.equal(grad1, want1)
    with torch.no_grad():
        assert not op(input1, input2, 1, 2, 1, 1, 2).requires_grad
    # a pass whose output is used only in part still gives both gradients (zeros where unused)
    input2.requires_grad_(True)
    grads = torch.autograd.grad(op(input1, input2, 1, 2, 1, 1, 2)[:, :1].sum(), (input1, input2))
    assert all(g.shape == t.shape for g, t in zip(grads, (input1, input2)))
    assert torch.autograd.gradcheck(lambda a, b: op(a, b, 1, 2, 1, 1, 2), (input1, input2))
