"""A few calls of each GPU correlation kernel at DistanceNet's training shape (FlowNetC, batch 36), meant to run
under Nsight Compute, which device_run.sh's `ncu` stage does:

    ncu --clock-control none --section SpeedOfLight ... python benchmarks/profile_correlation.py [--backend cuda]
"""

import argparse

import torch

import distancenet_ops


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--backend", default="cuda")
    parser.add_argument("--batch", type=int, default=36)
    parser.add_argument("--dtypes", default="float32,bfloat16")
    args = parser.parse_args(argv)
    for dtype in [getattr(torch, name) for name in args.dtypes.split(",")]:
        first = torch.randn(args.batch, 256, 32, 96, device="cuda", dtype=dtype, requires_grad=True)
        second = torch.randn_like(first, requires_grad=True)
        out = distancenet_ops.correlation(first, second, max_displacement=20, stride2=2, padding=20,
                                          backend=args.backend)
        torch.autograd.grad(out, (first, second), torch.randn_like(out))
        torch.cuda.synchronize()


if __name__ == "__main__":
    main()
