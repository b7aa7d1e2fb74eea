"""A few calls of each GPU correlation kernel at DistanceNet's training shape (FlowNetC, batch 36), meant to run
under Nsight Compute, which device_run.sh's `ncu` stage does:

    ncu --clock-control none --section SpeedOfLight ... python benchmarks/profile_correlation.py [--backend cuda]

--backend takes bench_correlation.py's variant names too, e.g. cuda[f32mask].
"""

import argparse

import torch

import distancenet_ops
from bench_correlation import split_variant, use_variant


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--backend", default="cuda", help="a backend, or a variant of one: cuda[f32mask]")
    parser.add_argument("--batch", type=int, default=36)
    parser.add_argument("--dtypes", default="float32,bfloat16")
    args = parser.parse_args(argv)
    use_variant(args.backend)
    backend = split_variant(args.backend)[0]
    for dtype in [getattr(torch, name) for name in args.dtypes.split(",")]:
        first = torch.randn(args.batch, 256, 32, 96, device="cuda", dtype=dtype, requires_grad=True)
        second = torch.randn_like(first, requires_grad=True)
        out = distancenet_ops.correlation(first, second, max_displacement=20, stride2=2, padding=20,
                                          backend=backend)
        torch.autograd.grad(out, (first, second), torch.randn_like(out))
        torch.cuda.synchronize()


if __name__ == "__main__":
    main()
