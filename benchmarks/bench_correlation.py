"""Benchmark the correlation op: every available backend, forward / forward+backward (/ backward alone on a GPU).

    python benchmarks/bench_correlation.py                      # CPU: FlowNetC at C=256, 32x96, batches 1 and 9
    python benchmarks/bench_correlation.py --device cuda        # GPU: batches 9, 36 and FlowNet's 8 x 256 x 48x64
    python benchmarks/bench_correlation.py --quick --backends cpu,torch
    python benchmarks/bench_correlation.py --device cuda --geometry pwcnet --batches 8x128x64x96   # PWC-Net's d = 4

Prints a table and appends one CSV row per measurement to benchmarks/results/correlation.csv (--csv PATH).
Every backend is first checked against the `torch` backend on the benchmark's own inputs; one that does not match
is reported and not timed (the others still are).

FLOPs: 2*B*C*D*D*Ho*Wo for the forward (times k*k with a patch of kernel_size k), twice that for the backward.
The floor is what the device measured in the same run allows: on a GPU max(minimum bytes / copy bandwidth,
FLOPs / matmul rate of the unit the backend uses), the minimum bytes being the inputs read once and the outputs
written once; on the CPU FLOPs / float32 GEMM rate.
spatial-correlation-sampler (the peer) is timed as users call it: unnormalised, (B, 21, 21, H, W), no padding.
"""

import argparse
import csv
import datetime
import io
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

import distancenet_ops
from distancenet_ops._params import check_params
from distancenet_ops.info import KNOBS

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CSV = ROOT / "benchmarks" / "results" / "correlation.csv"
COLUMNS = ["op", "backend", "pass", "shape", "dtype", "median_ms", "gflops_achieved", "floor_ms",
           "fraction_of_floor", "speedup_vs_torch", "speedup_vs_peer", "device", "torch", "cuda", "git_sha", "date"]
FLOWNETC = dict(kernel_size=1, max_displacement=20, stride1=1, stride2=2, padding=20)
# PWC-Net's cost volumes: displacement 4 at every pyramid level, every position, same-size output
PWCNET = dict(kernel_size=1, max_displacement=4, stride1=1, stride2=1, padding=4)
GEOMETRIES = {"flownetc": FLOWNETC, "pwcnet": PWCNET}
GEOMETRY_KEYS = tuple(FLOWNETC)
DISTANCENET_FEATURES = (256, 32, 96)  # (C, H, W) of the conv3 features FlowNetC correlates at DistanceNet's 768x256
PEER = "spatial_correlation_sampler"
PASSES = ("forward", "forward+backward", "backward")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16, "float64": torch.float64}
# The GPU unit each backend's kernels run on, which sets the arithmetic part of its floor: the cuda backend's
# channels-last kernels (the default on sm_80+) use tensor cores for every dtype (float32 as 3xTF32), its NCHW
# kernels (cuda[nchw]) FFMA; Triton's tl.dot is on tensor cores for every dtype (float32 as 3xTF32); the torch
# backend is cuBLAS (TF32 only where allowed); the peer is FFMA throughout.
def gpu_unit(backend, dtype, pass_name):
    backend, variant = split_variant(backend)
    if backend == "cuda":
        # the NCHW band kernels and the generic ones (cuda[direct], at k > 1 or stride1 > 1) run on FFMA
        return "ffma" if {"nchw", "direct"} & set((variant or "").split("+")) else "tensor"
    return {"triton": "tensor", "torch": "cublas"}.get(backend, "ffma")


try:
    from distancenet_ops.triton.correlation import F32_MODE as DEFAULT_TRITON_F32
    from distancenet_ops.triton.correlation import FORWARD_MODE as DEFAULT_TRITON_FORWARD
    from distancenet_ops.triton.correlation import LAYOUT as DEFAULT_TRITON_LAYOUT
    from distancenet_ops.triton.correlation import TRANSPOSE as DEFAULT_TRITON_TRANSPOSE
    from distancenet_ops.triton.correlation import EAGER as DEFAULT_TRITON_EAGER
except ImportError:  # no triton installed
    DEFAULT_TRITON_LAYOUT = DEFAULT_TRITON_F32 = DEFAULT_TRITON_FORWARD = DEFAULT_TRITON_TRANSPOSE = None
    DEFAULT_TRITON_EAGER = None


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--batches", default=None,
                        help="comma-separated batch sizes of C=256, 32x96, or BxCxHxW shapes, timed in this order "
                             "(default: cpu 1,9; cuda 9,36 and FlowNet's 8x256x48x64)")
    parser.add_argument("--dtypes", default=None,
                        help="comma-separated, of " + ", ".join(DTYPES) + " (default: cpu float32; cuda float32,"
                        "bfloat16,float16)")
    parser.add_argument("--backends", default=None,
                        help=f"comma-separated (default: every available one, and {PEER} if importable)")
    parser.add_argument("--repeats", type=int, default=None, help="timed repetitions (default: cpu 15, cuda 100)")
    parser.add_argument("--variants", default="",
                        help="comma-separated kernel variants to time beside the defaults: triton[LAYOUT+F32] (see "
                        "distancenet_ops.triton.correlation.LAYOUTS and F32_MODES, e.g. triton[given], "
                        "triton[presplit], triton[op] for EAGER), cuda[nchw] (the NCHW FFMA kernels), "
                        "cuda[fwd2x3+bwd64] (the two-row forward tile and the 64-channel two-row backward tile: "
                        "the earlier defaults), cuda[fwd2x2] (two rows, two displacements), cuda[fwd1x3r168] "
                        "(the default tile with 168 registers), "
                        "cuda[f32cvt] (float32 split into TF32 parts by cvt.rna instead of the default masks), "
                        "cuda[f32mask] (the default split, named), cuda[cpasync] (the forward's stages copied by "
                        "cp.async, not the sm_90 tensor copy engine), cuda[tma] (the default copies on sm_90, named), "
                        "cuda[bwdg1] / cuda[bwdg2] (the backward with one or two channel groups of warps), "
                        "cuda[bwd128] / cuda[bwd256] (128 or 256 gradient channels a 16-bit backward block; the "
                        "default: 128 in the swapped backward, 256 in the band kernel where C > 128 and its stages "
                        "fit; float32's swapped backward always takes 64), cuda[bwdswap] / cuda[bwdband] (the "
                        "backward with the other input as the mma's A operand and the band in B fragments, the "
                        "default, or the band kernel), cuda[bwdn2] / cuda[bwdn3] (the swapped backward's n-tiles a "
                        "warp), cuda[direct] / cuda[pool] (at kernel_size > 1 or "
                        "stride1 > 1: the generic kernels, or the k = 1 band kernels plus an average pool, in both "
                        "passes; the default pools the backward always and the forward where stride1 <= "
                        "2 kernel_size)")
    parser.add_argument("--passes", default=None,
                        help="comma-separated, of " + ", ".join(PASSES) + " (default: all three on cuda; forward "
                        "and forward+backward on cpu, where backward alone is not timed). A forward-only run "
                        "checks and times a forward change without compiling the Triton backward's candidates")
    parser.add_argument("--graph", action="store_true",
                        help="on cuda, also time each pass as a CUDA graph of one call per input pair, replayed "
                        "(rows with pass PASS@graph): the GPU's time for a call without the host's Python and "
                        "launches, which the eager rows include wherever the host falls behind the GPU; not for the peer)")
    parser.add_argument("--geometry", default="flownetc",
                        help="the op's parameters: " + " or ".join(GEOMETRIES) + " (" + "; ".join(
                            f"{name}: {geometry_parameters(params)}" for name, params in GEOMETRIES.items())
                        + "), or all five as KEY=VALUE,... "
                        "(default flownetc). Rows of any other geometry name it in their shape column, e.g. "
                        "36x256x32x96@pwcnet")
    parser.add_argument("--quick", action="store_true", help="the first shape only, few repetitions (a smoke test)")
    parser.add_argument("--csv", default=str(DEFAULT_CSV), help="CSV to append to ('' to write none)")
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is visible")
    if args.repeats is not None and args.repeats < 1:
        parser.error(f"--repeats must be positive, got {args.repeats}")
    if args.passes is None:
        args.passes = [p for p in PASSES if args.device != "cpu" or p != "backward"]
    else:
        named = args.passes.split(",")
        if any(p not in PASSES for p in named):
            parser.error(f"--passes: expected a comma-separated list of {', '.join(PASSES)}, got {args.passes!r}")
        if args.device == "cpu" and "backward" in named:
            parser.error("--passes: backward alone is timed on cuda only (on the CPU it is forward+backward)")
        args.passes = named
    if args.graph and args.device != "cuda":
        parser.error("--graph times CUDA graphs: it needs --device cuda")
    try:
        args.geometry = parse_geometry(args.geometry)
    except ValueError as error:
        parser.error(f"--geometry: {error}")
    return args


def parse_geometry(text):
    """The op parameters of a --geometry value: a preset's name, or every parameter as KEY=VALUE."""
    if text in GEOMETRIES:
        return dict(GEOMETRIES[text])
    try:
        pairs = dict(item.split("=", 1) for item in text.split(","))
        params = {key: int(value) for key, value in pairs.items()}
    except ValueError:
        params = None
    if params is None or set(params) != set(GEOMETRY_KEYS):
        raise ValueError(f"expected {' or '.join(GEOMETRIES)}, or {', '.join(k + '=N' for k in GEOMETRY_KEYS)}; "
                         f"got {text!r}")
    check_params(**params)  # the op's own checks: a ValueError naming the parameter
    return params


def geometry_parameters(geometry):
    """The parameters as --geometry spells them out: kernel_size=1, max_displacement=20, ..."""
    return ", ".join(f"{key}={value}" for key, value in geometry.items())


def geometry_label(geometry):
    """A preset's name, else the parameters in short (k1d8s1s2p8: kernel_size, max_displacement, stride1, stride2,
    padding)."""
    for name, preset in GEOMETRIES.items():
        if geometry == preset:
            return name
    return "k{kernel_size}d{max_displacement}s{stride1}s{stride2}p{padding}".format(**geometry)


def peer_computes(geometry):
    """Whether the peer's call in make_forward computes this geometry: it is timed for kernel_size 1, stride1 1
    and padding = max_displacement only (a same-size output, as FlowNetC and PWC-Net use it)."""
    return (geometry["kernel_size"] == 1 and geometry["stride1"] == 1
            and geometry["padding"] == geometry["max_displacement"])


# ---- what to run ----------------------------------------------------------------------------------------------

def shapes_for(args):
    """(B, C, H, W) list."""
    if args.batches:
        try:
            shapes = [tuple(int(n) for n in item.split("x")) if "x" in item else (int(item), *DISTANCENET_FEATURES)
                      for item in args.batches.split(",")]
        except ValueError:
            shapes = []
        if not shapes or any(len(shape) != 4 or min(shape) < 1 for shape in shapes):
            sys.exit(f"--batches must be comma-separated batch sizes or BxCxHxW shapes, got {args.batches!r}")
    elif args.device == "cpu":
        shapes = [(1, *DISTANCENET_FEATURES), (9, *DISTANCENET_FEATURES)]
    else:
        shapes = [(9, *DISTANCENET_FEATURES), (36, *DISTANCENET_FEATURES), (8, 256, 48, 64)]
    return shapes[:1] if args.quick else shapes


def dtypes_for(args):
    names = args.dtypes.split(",") if args.dtypes else (["float32"] if args.device == "cpu"
                                                         else ["float32", "bfloat16", "float16"])
    unknown = [n for n in names if n not in DTYPES]
    if unknown:
        sys.exit(f"--dtypes: unknown {unknown}; choose from {list(DTYPES)}")
    return [DTYPES[n] for n in names]


def peer_module():
    try:
        import spatial_correlation_sampler
        return spatial_correlation_sampler
    except ImportError:
        return None


def backends_for(args):
    status = distancenet_ops.available_backends()
    runnable = [name for name, s in status.items()
                if s["available"] and (args.device in s["devices"] or "any" in s["devices"])]
    # On the CPU the Triton backend only exists through its (very slow) interpreter: leave it out unless asked.
    if args.device == "cpu":
        runnable = [name for name in runnable if name != "triton"]
    if peer_module() is not None:
        runnable.append(PEER)
    wanted = args.backends.split(",") if args.backends else list(runnable)
    wanted += [v for v in filter(None, args.variants.split(",")) if split_variant(v)[0] in runnable]
    if not args.backends:
        return wanted
    if PEER in wanted and PEER not in runnable:  # a failed peer build must not cost the run of ours
        print(f"--backends: {PEER} is not importable; timing the others", file=sys.stderr)
        wanted.remove(PEER)
    for name in wanted:
        if split_variant(name)[0] not in runnable:
            reason = status.get(name, {}).get("reason") or ("not importable" if name == PEER else "unknown backend")
            sys.exit(f"--backends: {name!r} cannot run on {args.device}: {reason}")
    return wanted


def split_variant(backend):
    """'triton[given]' -> ('triton', 'given'); 'cuda' -> ('cuda', None)."""
    name, _, variant = backend.partition("[")
    return name, variant.rstrip("]") or None


# the extension's environment knobs (csrc/cuda/correlation.cu), read on every call
CUDA_KNOBS = tuple(knob for knob in KNOBS if knob.startswith("DISTANCENET_OPS_CUDA_"))


_triton_settings = None  # the Triton module settings the tuners' picks were made with


def forget_tunings(module):
    """Clear every Triton autotuner's picks in `module`, so that its next call tunes again."""
    import triton
    for value in vars(module).values():
        if isinstance(value, triton.runtime.Autotuner):
            value.cache.clear()
    if hasattr(module, "LAUNCHES"):  # (its hits check the tuners' picks anyway; this frees what they hold)
        module.LAUNCHES.clear()


def use_variant(backend):
    """Make the backend's kernels run in its variant (the triton layout) until the next call."""
    name, variant = split_variant(backend)
    if name == "triton":  # e.g. triton[given], triton[presplit], triton[given+presplit]
        from distancenet_ops.triton import correlation as triton_correlation
        triton_correlation.LAYOUT, triton_correlation.F32_MODE = DEFAULT_TRITON_LAYOUT, DEFAULT_TRITON_F32
        triton_correlation.FORWARD_MODE, triton_correlation.TRANSPOSE = DEFAULT_TRITON_FORWARD, DEFAULT_TRITON_TRANSPOSE
        triton_correlation.EAGER = DEFAULT_TRITON_EAGER
        for part in filter(None, (variant or "").split("+")):
            if part in triton_correlation.LAYOUTS:
                triton_correlation.LAYOUT = part
            elif part in triton_correlation.F32_MODES:
                triton_correlation.F32_MODE = part
            elif part in triton_correlation.FORWARD_MODES:
                triton_correlation.FORWARD_MODE = part
            elif part in triton_correlation.TRANSPOSES:
                triton_correlation.TRANSPOSE = part
            elif part in triton_correlation.EAGER_MODES:  # (how eager calls launch: no tuning to forget)
                triton_correlation.EAGER = part
            else:
                sys.exit(f"--variants: unknown triton variant {part!r} (a layout of {triton_correlation.LAYOUTS}, "
                         f"a float32 mode of {triton_correlation.F32_MODES}, a forward of "
                         f"{triton_correlation.FORWARD_MODES}, a transpose of {triton_correlation.TRANSPOSES} "
                         f"or an eager mode of {triton_correlation.EAGER_MODES}, joined by +)")
        settings = (triton_correlation.LAYOUT, triton_correlation.F32_MODE, triton_correlation.FORWARD_MODE,
                    triton_correlation.TRANSPOSE)
        global _triton_settings
        if settings != _triton_settings:
            # The tuners' key holds neither the layout nor the modes (the op runs one set a process), so without
            # this a variant would run the block shapes tuned for the one before it: in v61 "nhwc-all" ran the
            # picks of "nhwc", whose NCHW band stores favour other shapes.
            forget_tunings(triton_correlation)
            _triton_settings = settings
    if name == "cuda":  # the extension reads these on every call
        for knob in CUDA_KNOBS:
            os.environ.pop(knob, None)
        for part in filter(None, (variant or "").split("+")):  # e.g. cuda[fwd2x3+bwd64]
            if part in ("nchw", "nhwc"):
                os.environ["DISTANCENET_OPS_CUDA_LAYOUT"] = part
            elif part in ("fwd1x3", "fwd2x3", "fwd2x2", "fwd1x3r168", "fwd2x3r168", "fwd1x3s3", "fwd1x3w",
                          "fwd2x3r168w"):
                os.environ["DISTANCENET_OPS_CUDA_FORWARD_TILE"] = part[3:]
            elif part in ("bwd64", "bwd128", "bwd256"):
                os.environ["DISTANCENET_OPS_CUDA_BACKWARD_CB"] = part[3:]
            elif part in ("bwdg1", "bwdg2"):  # the backward's channel groups (unset: the planner's rule)
                os.environ["DISTANCENET_OPS_CUDA_BACKWARD_GROUPS"] = part[4:]
            elif part in ("bwdband", "bwdswap"):  # the backward's operands: the band as A, or the other input
                os.environ["DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS"] = "band" if part == "bwdband" else "swapped"
            elif part in ("bwdn2", "bwdn3"):  # the swapped backward's n-tiles a warp (unset: the planner's rule)
                os.environ["DISTANCENET_OPS_CUDA_BACKWARD_NTILES"] = part[4:]
            elif part in ("f32mask", "f32cvt"):
                os.environ["DISTANCENET_OPS_CUDA_F32_SPLIT"] = part[3:]
            elif part in ("tiled", "aten"):  # tiled: the default, named so that earlier runs' commands still run
                os.environ["DISTANCENET_OPS_CUDA_TRANSPOSE"] = part
            elif part in ("tma", "cpasync"):  # the forward's stage copies (tma: the default on sm_90)
                os.environ["DISTANCENET_OPS_CUDA_FORWARD_COPY"] = "cp.async" if part == "cpasync" else part
            elif part in ("bwdtma", "bwdcpasync"):  # the 16-bit backward's row copies (tma: the default on sm_90)
                os.environ["DISTANCENET_OPS_CUDA_BACKWARD_COPY"] = "tma" if part == "bwdtma" else "cp.async"
            elif part in ("pool", "direct"):  # k > 1 or stride1 > 1: pooled band kernels or the generic ones
                os.environ["DISTANCENET_OPS_CUDA_PATCH"] = part
            else:
                sys.exit(f"--variants: unknown cuda variant {part!r} (nchw, nhwc, fwd1x3, fwd2x3, fwd2x2, "
                         f"fwd1x3r168, fwd2x3r168, fwd1x3s3, fwd1x3w, fwd2x3r168w, bwd64, bwd128, bwd256, bwdg1, "
                         f"bwdg2, bwdband, bwdswap, bwdn2, bwdn3, f32mask, f32cvt, tiled, aten, tma, cpasync, bwdtma, "
                         f"bwdcpasync, pool, direct, joined by +)")


def report_autotune():
    """Which candidate block shape the Triton autotuner kept for each kernel, and the next best ones (it re-tunes
    per dtype, so this is printed after each dtype's rows)."""
    from distancenet_ops.triton import correlation as triton_correlation
    kernels = {name: getattr(triton_correlation, name) for name in (
        "_correlation_forward_kernel", "_correlation_forward_rows_kernel", "_correlation_forward_flat_kernel",
        "_correlation_forward_tma_kernel",
        "_correlation_forward_window_kernel",
        "_correlation_grad1_kernel", "_correlation_grad2_kernel")}
    for name, kernel in kernels.items():  # (by the tuner's name: the two forward tuners share one kernel)
        timings = getattr(kernel, "configs_timings", None) or {}
        if not timings:
            continue  # not run with this dtype (another forward tuner took the calls)
        ranked = sorted(timings.items(), key=lambda item: item[1])[:3]
        # configs_timings holds the last tuning (one tuning key), best_config the last call's pick, which may be
        # another key's from the tuner's cache: name both where they differ
        last_call = getattr(kernel, "best_config", None)
        also = "" if last_call is None or last_call == ranked[0][0] else f" (the last call ran {last_call})"
        # timings are [median, p20, p80] lists in ms
        print(f"    autotune {name}: last tuning of {len(timings)} kept {ranked[0][0]}{also}; best: "
              + "; ".join(f"{config} {t[0] if isinstance(t, (list, tuple)) else t:.3f} ms"
                          for config, t in ranked), flush=True)


def make_forward(backend, shape, geometry=FLOWNETC):
    """f(input1, input2) -> the cost volume as that backend computes it."""
    backend = split_variant(backend)[0]
    if backend != PEER:
        return lambda a, b: distancenet_ops.correlation(a, b, **geometry, backend=backend)
    side = distancenet_ops.CorrelationParams(**geometry).side
    sampler = peer_module().SpatialCorrelationSampler(kernel_size=1, patch_size=side, stride=1, padding=0,
                                                      dilation_patch=geometry["stride2"])
    return lambda a, b: sampler(a, b)


def as_ours(backend, out, shape):
    """The peer's (B, D, D, H, W) unnormalised volume in our (B, D*D, H, W) / C convention."""
    if backend != PEER:
        return out
    return out.reshape(shape[0], -1, *out.shape[-2:]) / shape[1]


# ---- measured ceilings ----------------------------------------------------------------------------------------

def gemm_rate(device, dtype, allow_tf32=False, n=4096):
    """Measured FLOP/s of a square matmul."""
    if device == "cpu":
        n = 2048
    a, b = (torch.randn(n, n, device=device).to(dtype) for _ in range(2))
    previous = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = allow_tf32
    try:
        seconds = median_time(lambda: a @ b, device, repeats=10, warmup=3)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = previous
    return 2 * n ** 3 / seconds


def copy_bandwidth(device):
    """Measured bytes/s of a large device-to-device copy (bytes read + written)."""
    n = 256 * 2 ** 20  # 1 GiB of float32, far beyond L2
    src = torch.empty(n, device=device)
    dst = torch.empty_like(src)
    seconds = median_time(lambda: dst.copy_(src), device, repeats=10, warmup=3)
    return 2 * n * 4 / seconds


def ceilings(device):
    if device == "cpu":
        return {"gemm_float32": gemm_rate("cpu", torch.float32)}
    return {
        "bandwidth": copy_bandwidth(device),
        "ffma": gemm_rate(device, torch.float32, allow_tf32=False),
        "tf32": gemm_rate(device, torch.float32, allow_tf32=True),
        "bfloat16": gemm_rate(device, torch.bfloat16),
        "float16": gemm_rate(device, torch.float16),
    }


def matmul_rate(backend, dtype, ceiling, pass_name):
    """FLOP/s of the unit this backend's pass runs on (for float32 on tensor cores: the TF32 rate over the three
    products per multiply-add of 3xTF32, unless TF32 itself is allowed)."""
    if "gemm_float32" in ceiling:
        return ceiling["gemm_float32"]  # the CPU kernels compute in float32 whatever the input dtype
    if dtype == torch.float64:
        return ceiling["ffma"] / 2  # no float64 matmul measured; FP64 FMA units are at most this fast
    unit = gpu_unit(backend, dtype, pass_name)
    if dtype in (torch.bfloat16, torch.float16) and unit in ("tensor", "cublas"):
        return ceiling["bfloat16" if dtype == torch.bfloat16 else "float16"]
    tf32_allowed = torch.get_float32_matmul_precision() != "highest"
    if unit == "tensor":
        return ceiling["tf32"] / (1 if tf32_allowed else 3)
    if unit == "cublas" and torch.backends.cuda.matmul.allow_tf32:
        return ceiling["tf32"]
    return ceiling["ffma"]


def arithmetic_seconds(backend, dtype, shape, pass_name, ceiling, geometry=FLOWNETC):
    """FLOPs / unit rate, per kernel pass (forward+backward may use two units)."""
    parts = ["forward", "backward"] if pass_name == "forward+backward" else [pass_name]
    return sum(work(shape, dtype, part, geometry)[0] / matmul_rate(backend, dtype, ceiling, part) for part in parts)


def work(shape, dtype, pass_name, geometry=FLOWNETC):
    """(FLOPs, minimum bytes) of one pass: 2*B*C*D*D*Ho*Wo forward (times kernel_size^2 for a patch), twice that
    backward."""
    b, c, h, w = shape
    params = distancenet_ops.CorrelationParams(**geometry)
    side = params.side
    out_h, out_w = params.output_size(h, w)
    forward_flops = 2 * b * c * side * side * out_h * out_w * params.kernel_size ** 2
    size = torch.finfo(dtype).bits // 8
    inputs, volume = 2 * b * c * h * w, b * side * side * out_h * out_w
    forward = (forward_flops, (inputs + volume) * size)
    backward = (2 * forward_flops, (volume + 2 * inputs) * size)  # grad_out and both inputs read, both grads written
    if pass_name == "forward":
        return forward
    if pass_name == "backward":
        return backward
    return forward[0] + backward[0], forward[1] + backward[1]


# ---- timing ---------------------------------------------------------------------------------------------------

def median_time(fn, device, repeats, warmup):
    """Median seconds of fn() over `repeats` calls after `warmup` calls."""
    for _ in range(warmup):
        fn()
    if device == "cpu":
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return statistics.median(times)
    torch.cuda.synchronize()
    pairs = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)) for _ in range(repeats)]
    for start, end in pairs:
        start.record()
        fn()
        end.record()
    torch.cuda.synchronize()
    return statistics.median(start.elapsed_time(end) for start, end in pairs) / 1e3


def rotating_inputs(shape, dtype, device, requires_grad):
    """Enough independent input pairs that cycling through them always misses the GPU's L2."""
    b, c, h, w = shape
    sets = 1
    if device != "cpu":
        l2 = getattr(torch.cuda.get_device_properties(device), "L2_cache_size", 50 * 2 ** 20)
        per_set = 2 * b * c * h * w * (torch.finfo(dtype).bits // 8)
        sets = max(2, math.ceil(2 * l2 / per_set))
    generator = torch.Generator(device="cpu").manual_seed(0)
    pairs = []
    for _ in range(sets):
        a, b2 = (torch.randn(shape, generator=generator).to(device=device, dtype=dtype).requires_grad_(requires_grad)
                 for _ in range(2))
        pairs.append((a, b2))
    return pairs


def _pass_function(forward, pass_name, pairs):
    """A function doing one call of the pass on the next input pair (cycling through them)."""
    state = {"i": 0}

    def next_pair():
        state["i"] = (state["i"] + 1) % len(pairs)
        return pairs[state["i"]]

    if pass_name == "forward":
        def fn():
            with torch.no_grad():
                forward(*next_pair())
    elif pass_name == "forward+backward":
        grads = {}

        def fn():
            a, b = next_pair()
            out = forward(a, b)
            grad = grads.setdefault(out.shape, torch.ones_like(out))
            torch.autograd.grad(out, (a, b), grad)
    else:  # backward alone: outputs built once per input pair, outside the timed region
        outs = [forward(a, b) for a, b in pairs]
        grads = [torch.ones_like(o) for o in outs]

        def fn():
            i = state["i"] = (state["i"] + 1) % len(pairs)
            torch.autograd.grad(outs[i], pairs[i], grads[i], retain_graph=True)
    return fn


def time_pass(forward, pass_name, pairs, device, repeats, warmup):
    fn = _pass_function(forward, pass_name, pairs)
    if device == "cpu" or pass_name != "forward":
        return median_time(fn, device, repeats, warmup)
    try:
        from triton.testing import do_bench
    except ImportError:
        return median_time(fn, device, repeats, warmup)
    return do_bench(fn, warmup=25, rep=max(100, repeats), return_mode="median") / 1e3


GRAPH_CALLS = 64  # the most calls (one per input pair) one CUDA graph holds


def time_pass_graph(forward, pass_name, pairs, repeats):
    """Median seconds a call when one call per input pair is captured in a CUDA graph and the graph replayed, with
    L2 flushed before every replay as do_bench does: the kernels' own time, with none of the host's. A backend
    whose calls cannot be captured raises here, and the caller's stream is current again whatever happens."""
    # The flush before each replay leaves every pair's first read cold, so the graph needs no more pairs than it
    # needs calls for a stable replay time. A tiny shape has thousands of pairs (enough for eager calls to miss
    # L2), and a graph of them all, each a torch-backend forward+backward of many launches, took minutes to capture
    # and replay: tests/test_bench_correlation.py's graph test at 2x16x8x12 ran past 150 s on an H200.
    pairs = pairs[:GRAPH_CALLS]
    caller = torch.cuda.current_stream()
    capture = torch.cuda.Stream()
    capture.wait_stream(caller)
    try:
        # Everything on the capture stream, the backward pass's forward outputs too: autograd runs a backward op on
        # its forward op's stream, and a launch on any other stream during the capture invalidates it.
        with torch.cuda.stream(capture):
            fn = _pass_function(forward, pass_name, pairs)
            for _ in range(len(pairs)):  # warm-up on a side stream, as torch.cuda.graph asks
                fn()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, stream=capture):
            for _ in range(len(pairs)):
                fn()
    finally:
        # torch.cuda.graph leaves its stream current where the capture fails; the peer, timed later, launches on
        # the legacy default stream, which does not wait for a non-blocking one: it would read unfinished inputs
        torch.cuda.set_stream(caller)
        caller.wait_stream(capture)
    flush = torch.empty(256 * 2 ** 20, dtype=torch.int8, device="cuda")
    events = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)) for _ in range(repeats)]
    graph.replay()
    for start, end in events:
        flush.zero_()
        start.record()
        graph.replay()
        end.record()
    torch.cuda.synchronize()
    del graph
    return statistics.median(start.elapsed_time(end) for start, end in events) / 1e3 / len(pairs)


# ---- verification ---------------------------------------------------------------------------------------------

def verify(backend, forward, pairs, dtype, passes, shape, geometry=FLOWNETC):
    """None if the backend's output (and gradients, when timed) match the torch backend's on these inputs, else
    what does not."""
    a, b = (t.detach().clone().requires_grad_(True) for t in pairs[0])
    ra, rb = (t.detach().clone().requires_grad_(True) for t in pairs[0])
    out = as_ours(backend, forward(a, b), shape)
    ref = distancenet_ops.correlation(ra, rb, **geometry, backend="torch")
    checks = [("output", out, ref)]
    if any(p != "forward" for p in passes):
        grad = torch.randn(ref.shape, generator=torch.Generator(device="cpu").manual_seed(1)).to(ref)
        checks += zip(("grad input1", "grad input2"), torch.autograd.grad(out, (a, b), grad),
                      torch.autograd.grad(ref, (ra, rb), grad))
    relative = {torch.float64: 1e-10, torch.float32: 1e-4}.get(dtype, 3e-2)
    for what, got, want in checks:
        error = (got.double() - want.double()).abs().max().item()
        bound = relative * want.double().abs().max().item() + 1e-30
        if not error <= bound:  # also catches NaN
            return (f"backend {backend!r} does not match the torch backend ({what}, shape {shape}, {dtype}): "
                    f"max abs error {error:.3g} > {bound:.3g}; not timing a wrong kernel")
    return None


# ---- report ---------------------------------------------------------------------------------------------------

def device_name(device):
    if device != "cpu":
        return torch.cuda.get_device_name(device)
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f" ({os.cpu_count()} cores, {torch.get_num_threads()} threads)"
    except OSError:
        pass
    import platform
    return platform.processor() or platform.machine()


def git_sha():
    """The commit the rows come from: DISTANCENET_GIT_SHA when set (the device machine's copy of the tree keeps an
    older .git, so device_run.sh callers name the commit), else git describe."""
    if os.environ.get("DISTANCENET_GIT_SHA"):
        return os.environ["DISTANCENET_GIT_SHA"]
    try:
        # "-dirty" when the tree has uncommitted changes: the row then names no commit exactly
        return subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=7"], cwd=ROOT,
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _rows_under_columns(text, path):
    """The rows of CSV text as dicts of COLUMNS. A file begun by an older bench has fewer columns in its header;
    its rows may be in that older form or, appended later under the stale header, in COLUMNS' form."""
    records = list(csv.reader(io.StringIO(text)))
    header, body = records[0], records[1:]
    unknown = set(header) - set(COLUMNS)
    if unknown:
        raise ValueError(f"{path}: columns {sorted(unknown)} are not this bench's; write to another --csv")
    rows = []
    for number, record in enumerate(body, start=2):
        names = header if len(record) == len(header) else COLUMNS if len(record) == len(COLUMNS) else None
        if names is None:
            raise ValueError(f"{path}, line {number}: {len(record)} fields, expected {len(header)} or {len(COLUMNS)}")
        rows.append({name: value for name, value in zip(names, record)})
    return rows


def append_csv(path, rows):
    """Append rows to the CSV, atomically (the old content plus the new rows replace the file in one step). A file
    whose header is an older bench's is rewritten under today's columns, its old rows kept (new columns empty)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    old = path.read_text() if path.exists() else ""
    old_rows = None
    if old and next(csv.reader(io.StringIO(old))) != COLUMNS:
        old_rows = _rows_under_columns(old, path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            if old and old_rows is None:
                f.write(old)
            else:
                writer.writeheader()
                writer.writerows(old_rows or [])
            writer.writerows(rows)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def ratio(times, key, seconds):
    return f"{times[key] / seconds:.2f}" if key in times else ""


def print_table(rows):
    header = ["backend", "pass", "shape", "dtype", "median_ms", "gflops_achieved", "floor_ms", "fraction_of_floor",
              "speedup_vs_torch", "speedup_vs_peer"]
    widths = [max(len(h), *(len(str(r[h])) for r in rows)) for h in header]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for r in rows:
        print("  ".join(str(r[h]).ljust(w) for h, w in zip(header, widths)))


def measurement_row(common, backend, timed_pass, pass_name, shape, dtype, seconds, ceiling, torch_ms,
                    geometry=FLOWNETC):
    """The CSV row of one timing (timed_pass: pass_name, or pass_name@graph), remembering the baselines' times in
    torch_ms so that later rows of the same timed pass, shape and dtype carry their speedups over them. A geometry
    other than FlowNetC's is named in the shape column (SHAPE@NAME), so old rows keep their meaning."""
    flops, nbytes = work(shape, dtype, pass_name, geometry)
    floor = arithmetic_seconds(backend, dtype, shape, pass_name, ceiling, geometry)
    if "bandwidth" in ceiling:
        floor = max(floor, nbytes / ceiling["bandwidth"])
    key = (timed_pass, shape, dtype)
    if backend in ("torch", PEER):
        torch_ms[(backend,) + key] = seconds
    shape_label = "x".join(map(str, shape)) + ("" if geometry == FLOWNETC else f"@{geometry_label(geometry)}")
    return dict(common, backend=backend, **{"pass": timed_pass}, shape=shape_label,
                dtype=str(dtype).replace("torch.", ""), median_ms=f"{seconds * 1e3:.3f}",
                gflops_achieved=f"{flops / seconds / 1e9:.1f}", floor_ms=f"{floor * 1e3:.3f}",
                fraction_of_floor=f"{floor / seconds:.3f}", speedup_vs_torch=ratio(torch_ms, ("torch",) + key, seconds),
                speedup_vs_peer=ratio(torch_ms, (PEER,) + key, seconds))


def main(argv=None):
    args = parse_args(argv)
    device = args.device
    repeats = args.repeats or (3 if args.quick else 15 if device == "cpu" else 100)
    warmup = 1 if args.quick else 3
    passes = args.passes
    backends = backends_for(args)
    # the baselines (torch, then the peer) first, so that every other row can carry its speedup over them
    backends = sorted(backends, key=lambda name: {"torch": 0, PEER: 1}.get(name, 2))
    geometry = args.geometry
    if PEER in backends and not peer_computes(geometry):
        print(f"{PEER} is not timed: its call here computes kernel_size 1, stride1 1 and padding = "
              f"max_displacement only (geometry {geometry_label(geometry)})")
        backends = [name for name in backends if name != PEER]
    ceiling = ceilings(device)
    print(f"geometry: {geometry_label(geometry)} ({geometry_parameters(geometry)})")
    print(f"device: {device_name(device)}; torch {torch.__version__}; measured: "
          + ", ".join(f"{k} {v / 1e9:.0f} {'GB/s' if k == 'bandwidth' else 'GFLOP/s'}" for k, v in ceiling.items()))

    rows, torch_ms, written = [], {}, 0
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    common = dict(op="correlation", device=device_name(device), torch=torch.__version__,
                  cuda=torch.version.cuda or "", git_sha=git_sha(), date=date)
    for shape in shapes_for(args):
        for dtype in dtypes_for(args):
            pairs = rotating_inputs(shape, dtype, device, requires_grad=True)
            for backend in backends:
                if backend == PEER and dtype not in (torch.float32, torch.float64):
                    continue  # the peer has no 16-bit kernels
                use_variant(backend)
                forward = make_forward(backend, shape, geometry)
                try:
                    mismatch = verify(backend, forward, pairs, dtype, passes, shape, geometry)
                except Exception as error:  # a variant that does not build or run here: report it, time the rest
                    mismatch = f"backend {backend!r} failed on shape {shape}, {dtype}: {type(error).__name__}: {error}"
                if mismatch:
                    print(f"  MISMATCH: {mismatch}", flush=True)
                    continue
                for pass_name in passes:
                    timings = [(pass_name, time_pass(forward, pass_name, pairs, device, repeats, warmup))]
                    # (not the peer: its kernels launch on the legacy default stream, which no capture records)
                    if args.graph and backend != PEER:
                        try:
                            timings.append((f"{pass_name}@graph",
                                            time_pass_graph(forward, pass_name, pairs, repeats)))
                        except Exception as error:  # noqa: BLE001 (report it, keep the eager row)
                            print(f"  {backend} {pass_name}: no CUDA graph ({type(error).__name__}: "
                                  f"{str(error).splitlines()[0] if str(error) else ''})", flush=True)
                    for timed_pass, seconds in timings:
                        rows.append(measurement_row(common, backend, timed_pass, pass_name, shape, dtype, seconds,
                                                    ceiling, torch_ms, geometry))
                        print(f"  {backend:>28} {timed_pass:<23} {rows[-1]['shape']:<14} {rows[-1]['dtype']:<9}"
                              f" {rows[-1]['median_ms']:>9} ms", flush=True)
                if split_variant(backend)[0] == "triton":
                    report_autotune()
                if args.csv and len(rows) > written:
                    # after every backend, not once at the end: a run cut short by its time limit keeps its rows
                    append_csv(args.csv, rows[written:])
                    written = len(rows)
    print()
    print_table(rows)
    if args.csv:
        print(f"\nappended {len(rows)} rows to {args.csv}")


if __name__ == "__main__":
    main()
