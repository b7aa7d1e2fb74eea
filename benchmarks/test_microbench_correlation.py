"""pytest-benchmark microbenchmarks of the correlation op on the CPU: `pytest benchmarks` (not part of `pytest tests`).

A smaller FlowNetC-style problem than bench_correlation.py (batch 1, C=64, 16x48, max_displacement 8), so that the
pure-torch baseline also finishes quickly; forward and forward+backward for the `cpu` and `torch` backends.
"""

import pytest
import torch

import distancenet_ops

SHAPE = (1, 64, 16, 48)
CONFIG = dict(kernel_size=1, max_displacement=8, stride1=1, stride2=2, padding=8)
BACKENDS = [pytest.param(name, marks=pytest.mark.skipif(
    not distancenet_ops.available_backends()[name]["available"],
    reason=str(distancenet_ops.available_backends()[name]["reason"]))) for name in ("cpu", "torch")]


@pytest.fixture
def inputs():
    generator = torch.Generator().manual_seed(0)
    return [torch.randn(SHAPE, generator=generator).requires_grad_(True) for _ in range(2)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_forward(benchmark, backend, inputs):
    benchmark.group = "correlation forward " + "x".join(map(str, SHAPE))
    with torch.no_grad():
        out = benchmark(distancenet_ops.correlation, *inputs, **CONFIG, backend=backend)
    reference = distancenet_ops.correlation(*inputs, **CONFIG, backend="torch")
    assert torch.allclose(out, reference, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_forward_backward(benchmark, backend, inputs):
    benchmark.group = "correlation forward+backward " + "x".join(map(str, SHAPE))
    grad = torch.randn(SHAPE[0], 81, *SHAPE[2:], generator=torch.Generator().manual_seed(1))

    def step():
        out = distancenet_ops.correlation(*inputs, **CONFIG, backend=backend)
        return torch.autograd.grad(out, inputs, grad)

    grads = benchmark(step)
    out = distancenet_ops.correlation(*inputs, **CONFIG, backend="torch")
    for got, want in zip(grads, torch.autograd.grad(out, inputs, grad)):
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-6)
