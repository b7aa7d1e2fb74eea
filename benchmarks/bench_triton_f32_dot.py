"""How fast Triton runs float32-accurate dots on the tensor cores, in the shape of the correlation kernels' GEMMs:
one BLOCK_M x BLOCK_N tile a program, a loop over K in BLOCK_K steps, both operands K-contiguous (the channels-last
tiles of the forward: f2 window rows times f1 pixels). Variants, each a kernel of this file:

    tf32x3    tl.dot(input_precision="tf32x3"): Triton splits both operands in registers on every k-step and runs
              three dots, each waited for before the next (sm_90, Triton 3.6: warp_group_dot_wait pendings = 0
              after every one of them)
    presplit  both operands' TF32 high parts and rests precomputed, three plain TF32 dots a k-step
    split4    ONE dot a k-step over 4 x BLOCK_K: the A tile split in registers and joined to (hi, hi, lo, lo) for
              every k, the B tile read from a precomputed (hi, lo) pair for every k as (hi, lo, hi, lo), so that
              sum_k' A'B' = sum_k (hi + lo)(hi + lo): the four TF32 products, lo x lo included, where 3xTF32 drops it.
              A single dot is what Triton's sm_90 pipeliner keeps asynchronous (its wgmmas chained, not waited for)
    tf32      one plain TF32 dot (10-bit mantissas: the speed of the unit, not float32 accuracy)
    bf16      bfloat16 operands, one dot (the 16-bit path's speed)

    python benchmarks/bench_triton_f32_dot.py [--programs 8448] [--tiles 64] [--k 256] [--check]

Each variant is checked against a float64 product first; the table gives median ms (triton.testing.do_bench), the
rate of the useful multiply-adds, and the largest error relative to the row's magnitude. (device_run.sh stage
`f32dot`.)
"""

import argparse

import torch
import triton
import triton.language as tl

from distancenet_ops.triton.correlation import _tf32_high  # the kernels' own split, rounded to nearest

VARIANTS = ("tf32x3", "presplit", "split4", "tf32", "bf16")
# (BLOCK_M, BLOCK_N, BLOCK_K, warps): the float32 and bfloat16 forward picks' GEMM shapes; each runs with three
# stages where its shared memory fits, else two (split4's 4 x BLOCK_K rows of B)
CONFIGS = {
    "128x64k64": (128, 64, 64, 8),
    "128x64k32": (128, 64, 32, 8),
    "128x32k64": (128, 32, 64, 4),
}


@triton.jit
def _tile_dots(a_ptr, b_ptr, alo_ptr, blo_ptr, c_ptr, K, TILES, VARIANT: tl.constexpr, BLOCK_M: tl.constexpr,
               BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr):
    # program t: C[t] (BLOCK_M x BLOCK_N) = A[t] (BLOCK_M x K) @ B[t]^T, B[t] (BLOCK_N x K), for tile t % TILES: a
    # few MB of operands that stay in L2, as the correlation's tiles do (programs of one tile write the same
    # values); every operand row is K-contiguous; split4's B rows hold (hi, lo) pairs, 2K floats a row
    t = (tl.program_id(0) % TILES).to(tl.int64)
    rm = tl.arange(0, BLOCK_M)
    rn = tl.arange(0, BLOCK_N)
    rk = tl.arange(0, BLOCK_K)
    a_rows = a_ptr + t * BLOCK_M * K + rm[:, None] * K
    acc = tl.zeros((BLOCK_M, BLOCK_N), tl.float32)
    if VARIANT == "split4":
        r4 = tl.arange(0, 4 * BLOCK_K)
        # B' row 4k + s is pair element s % 2 of channel k: (hi, lo, hi, lo)
        b_rows = b_ptr + t * BLOCK_N * 2 * K + rn[None, :] * 2 * K + (2 * (r4 // 4) + r4 % 2)[:, None]
        for k0 in range(0, K, BLOCK_K):
            a = tl.load(a_rows + k0 + rk[None, :])
            high = _tf32_high(a)
            low = a - high
            pair = tl.join(high, low)
            # (tl.join's new axis is the last: join(pair, pair)[k, j, i] = pair[k, j], so k' = 4k + 2j + i
            # holds high, high, low, low)
            a4 = tl.reshape(tl.join(pair, pair), (BLOCK_M, 4 * BLOCK_K))
            b4 = tl.load(b_rows + 2 * k0)
            acc = tl.dot(a4, b4, acc, input_precision="tf32")
    else:
        b_cols = t * BLOCK_N * K + rn[None, :] * K + rk[:, None]
        for k0 in range(0, K, BLOCK_K):
            a = tl.load(a_rows + k0 + rk[None, :])
            b = tl.load(b_ptr + b_cols + k0)
            if VARIANT == "presplit":
                a_lo = tl.load(alo_ptr + t * BLOCK_M * K + rm[:, None] * K + k0 + rk[None, :])
                b_lo = tl.load(blo_ptr + b_cols + k0)
                acc = tl.dot(a_lo, b, acc, input_precision="tf32")
                acc = tl.dot(a, b_lo, acc, input_precision="tf32")
                acc = tl.dot(a, b, acc, input_precision="tf32")
            elif VARIANT == "tf32x3":
                acc = tl.dot(a, b, acc, input_precision="tf32x3")
            elif VARIANT == "tf32":
                acc = tl.dot(a, b, acc, input_precision="tf32")
            else:
                acc = tl.dot(a, b, acc)
    tl.store(c_ptr + t * BLOCK_M * BLOCK_N + rm[:, None] * BLOCK_N + rn[None, :], acc)


def split_tf32(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(TF32 high part rounded to nearest, float32 rest) of x, as the kernels' _tf32_high."""
    high = ((x.view(torch.int32) + 0x1000) & ~0x1FFF).view(torch.float32)
    return high, x - high


def operands(tiles, block_m, block_n, k, device):
    generator = torch.Generator(device="cpu").manual_seed(0)
    a = torch.randn(tiles, block_m, k, generator=generator).to(device)
    b = torch.randn(tiles, block_n, k, generator=generator).to(device)
    return a, b


def launch(variant, a, b, config, programs, stages):
    """C = A @ B^T per tile with one variant, over `programs` programs (its operands prepared outside the timed
    launch)."""
    block_m, block_n, block_k, warps = config
    tiles, _, k = a.shape
    c = torch.empty(tiles, block_m, block_n, device=a.device)
    a_lo = b_lo = a
    if variant == "presplit":
        (a, a_lo), (b, b_lo) = split_tf32(a), split_tf32(b)
    elif variant == "split4":
        b = torch.stack(split_tf32(b), dim=-1).reshape(tiles, block_n, 2 * k)  # (hi, lo) pairs
    elif variant == "bf16":
        a, b = a.to(torch.bfloat16), b.to(torch.bfloat16)
    args = (a, b, a_lo, b_lo, c, k, tiles)
    meta = dict(VARIANT=variant, BLOCK_M=block_m, BLOCK_N=block_n, BLOCK_K=block_k, num_warps=warps,
                num_stages=stages)
    return c, lambda: _tile_dots[(programs,)](*args, **meta)


def largest_error(c, a, b):
    """max |C - A B^T| / max |row of A B^T|, against a float64 product."""
    exact = torch.bmm(a.double(), b.double().transpose(1, 2))
    return ((c.double() - exact).abs().amax() / exact.abs().amax()).item()


# how far each variant may be from the float64 product, relative to the largest entry (K = 256 unit normals):
# float32-accurate ones at float32's level, tf32 and bf16 at their mantissas'
TOLERANCE = {"tf32x3": 1e-5, "presplit": 1e-5, "split4": 1e-5, "tf32": 1e-2, "bf16": 5e-2}


def check(device, tiles=2, k=32, config=(32, 16, 16, 4)):
    """Each variant's largest relative error on small tiles, raising where one exceeds its TOLERANCE (with
    TRITON_INTERPRET=1 on the CPU: the interpreter computes tf32 dots in float32, so this checks the kernels'
    indexing and the split's sum, the GPU run their rounding)."""
    a, b = operands(tiles, config[0], config[1], k, device)
    errors = {}
    # (the interpreter's bfloat16 dots are wrong, as distancenet_ops.triton.correlation.dot_precision says)
    for variant in VARIANTS if device != "cpu" else VARIANTS[:-1]:
        c, run = launch(variant, a, b, config, 2 * tiles, 2)
        run()
        errors[variant] = largest_error(c, a, b)
        if not errors[variant] <= TOLERANCE[variant]:
            raise AssertionError(f"{variant}: relative error {errors[variant]:.2e} > {TOLERANCE[variant]:.0e}")
    return errors


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--programs", type=int, default=64 * 132, help="programs, one tile each (64 an SM of 132)")
    parser.add_argument("--tiles", type=int, default=64, help="distinct tiles (their operands stay in L2)")
    parser.add_argument("--k", type=int, default=256, help="the GEMMs' K (FlowNetC: 256 channels)")
    parser.add_argument("--check", action="store_true", help="only check every variant on small tiles (runs on the "
                        "CPU with TRITON_INTERPRET=1)")
    args = parser.parse_args(argv)
    if args.check:
        device = "cuda" if torch.cuda.is_available() else "cpu"
        print(check(device))
        return
    device = "cuda"
    print(f"device: {torch.cuda.get_device_name()}; torch {torch.__version__}, triton {triton.__version__}")
    print(f"{'tile':<10} {'variant':<9} {'stages':>6} {'ms':>8} {'TFLOP/s':>9} {'max rel err':>12}")
    for name, config in CONFIGS.items():
        a, b = operands(args.tiles, config[0], config[1], args.k, device)
        flops = 2 * args.programs * config[0] * config[1] * args.k
        for variant in VARIANTS:
            for stages in (3, 2):
                c, run = launch(variant, a, b, config, args.programs, stages)
                try:
                    run()
                except triton.runtime.errors.OutOfResources:
                    continue  # its shared memory does not fit with this many stages
                torch.cuda.synchronize()
                break
            else:
                print(f"{name:<10} {variant:<9} does not fit the shared memory with two stages")
                continue
            error = largest_error(c, a, b)
            if not error <= TOLERANCE[variant]:
                print(f"{name:<10} {variant:<9} MISMATCH: relative error {error:.2e} > {TOLERANCE[variant]:.0e}")
                continue
            ms = triton.testing.do_bench(run, warmup=25, rep=200)
            print(f"{name:<10} {variant:<9} {stages:>6} {ms:>8.4f} {flops / ms / 1e9:>9.1f} {error:>12.2e}",
                  flush=True)


if __name__ == "__main__":
    main()
