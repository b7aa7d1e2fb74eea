"""Compare two builds of the extension bit for bit: the forward and both gradients of one backend.

    PYTHONPATH=<old build> python benchmarks/compare_builds.py --save old.pt      # with the old build importable
    python benchmarks/compare_builds.py --against old.pt                         # with the new one

A kernel change that only reorders work (a new fill, a new staging, another tiling) must leave every value
unchanged; float64 bounds in the tests allow rounding differences that this catches. The inputs come from a fixed
seed on the CPU, so both runs see the same values; the cases are channels-last (the tensor-core kernels) and
contiguous (the NCHW-to-channels-last copy in front of them) in float32, bfloat16 and float16.
"""

import argparse
import os
import sys

import torch

import distancenet_ops
from distancenet.train import save_atomically

# The geometries the channels-last CUDA kernels are tested on (tests/test_correlation_cuda.py takes them from
# here, adding one the tiling planner must refuse): (B, C, H, W), (kernel_size, max_displacement, stride1, stride2,
# padding)
CASES = {
    "flownetc": ((2, 256, 32, 96), (1, 20, 1, 2, 20)),  # 5 n-tiles, 8 stages of channels
    "xtiles_ctail": ((2, 40, 9, 150), (1, 4, 1, 2, 4)),  # 3 n-tiles, two x-tiles, a partial last stage
    "s2_1": ((1, 24, 11, 61), (1, 4, 1, 1, 4)),
    "s2_3": ((1, 16, 13, 50), (1, 6, 1, 3, 2)),
    "pad_gt_d": ((1, 8, 7, 20), (1, 2, 1, 1, 5)),  # zero rows and columns staged by zero-filling copies
}
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
LAYOUTS = ("channels_last", "contiguous")


def results(backend, device, cases):
    """{case/dtype/layout: (out, grad1, grad2)} on the CPU. The generator is seeded afresh for every dtype and
    layout, so each of them correlates the same values (rounded to its dtype)."""
    found = {}
    for case in cases:
        shape, (k, d, s1, s2, pad) = CASES[case]
        for dtype_name, dtype in DTYPES.items():
            for layout in LAYOUTS:
                gen = torch.Generator().manual_seed(0)
                inputs = [torch.randn(shape, generator=gen).to(device, dtype) for _ in range(2)]
                if layout == "channels_last":
                    inputs = [t.contiguous(memory_format=torch.channels_last) for t in inputs]
                inputs = [t.requires_grad_() for t in inputs]
                out = distancenet_ops.correlation(*inputs, kernel_size=k, max_displacement=d, stride1=s1,
                                                  stride2=s2, padding=pad, backend=backend)
                grad = torch.randn(out.shape, generator=gen).to(device, dtype)
                grad1, grad2 = torch.autograd.grad(out, inputs, grad)
                found[f"{case}/{dtype_name}/{layout}"] = tuple(t.detach().cpu() for t in (out, grad1, grad2))
    return found


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--save", metavar="PATH", help="write this build's results to PATH")
    action.add_argument("--against", metavar="PATH", help="compare this build's results with those saved in PATH")
    parser.add_argument("--backend", default="cuda")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated, of " + ", ".join(CASES))
    args = parser.parse_args(argv)
    cases = args.cases.split(",")
    unknown = [case for case in cases if case not in CASES]
    if unknown:
        parser.error(f"--cases: unknown {', '.join(unknown)} (expected some of {', '.join(CASES)})")
    print(f"build: {os.path.dirname(distancenet_ops.__file__)}; backend {args.backend} on {args.device}")
    found = results(args.backend, args.device, cases)
    if args.save:
        save_atomically(found, args.save)
        print(f"saved {len(found)} results to {args.save}")
        return 0
    saved = torch.load(args.against)
    if saved.keys() != found.keys():
        sys.exit(f"--against: {args.against} holds other cases ({sorted(saved.keys() ^ found.keys())})")
    differing = 0
    for key, values in found.items():
        for name, new, old in zip(("out", "grad1", "grad2"), values, saved[key]):
            if not torch.equal(new, old):
                differing += 1
                print(f"DIFFERS {key} {name}: max |new - old| = {(new.double() - old.double()).abs().max().item():.3g}")
    print(f"{len(found) * 3 - differing} of {len(found) * 3} tensors identical bit for bit")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
