"""A few calls of each GPU correlation kernel at DistanceNet's training shape (FlowNetC, batch 36), meant to run
under Nsight Compute, which device_run.sh's `ncu` stage does:

    ncu --clock-control none --section SpeedOfLight ... python benchmarks/profile_correlation.py [--backend cuda]

--backend takes bench_correlation.py's variant names too, e.g. cuda[f32mask]. --tuned runs each dtype's call once
first (the Triton autotuner times its candidates there) and the profiled calls inside the NVTX range "profiled", so
that `ncu --nvtx --nvtx-include profiled/` sees the block shapes the tuner kept rather than the tuning launches
(device_run.sh: NCU_TUNED=1; without it the stage sets DISTANCENET_OPS_TRITON_AUTOTUNE=0, the first candidates).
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
    parser.add_argument("--tuned", action="store_true",
                        help="a first call per dtype outside the NVTX range 'profiled' (the autotuner's)")
    args = parser.parse_args(argv)
    use_variant(args.backend)
    backend = split_variant(args.backend)[0]
    for dtype in [getattr(torch, name) for name in args.dtypes.split(",")]:
        first = torch.randn(args.batch, 256, 32, 96, device="cuda", dtype=dtype, requires_grad=True)
        second = torch.randn_like(first, requires_grad=True)

        def call():
            out = distancenet_ops.correlation(first, second, max_displacement=20, stride2=2, padding=20,
                                              backend=backend)
            torch.autograd.grad(out, (first, second), torch.randn_like(out))
            torch.cuda.synchronize()

        if args.tuned:
            call()
        with torch.cuda.nvtx.range("profiled"):
            call()


if __name__ == "__main__":
    main()
