"""How much of the Triton TMA forward is its per-GEMM epilogue (the band's masked stores and the accumulator's
reset): the kernel in the block shape the autotuner keeps, timed with its stores (STORE=True, the op's "tma") and
without them (STORE=False: the same loop, copies and dots into one accumulator whose sum each program stores once),
at FlowNetC's DistanceNet shape on the GPU. Medians of triton.testing.do_bench, both in the same run; the raw
launch with stores is checked against the op first.

    python benchmarks/bench_triton_epilogue.py [--batch 36] [--dtypes float32,bfloat16]

(device_run.sh stage `epilogue`.)
"""

import argparse

import torch
import triton

import distancenet_ops
from distancenet_ops.triton import correlation as triton_correlation

FLOWNETC = distancenet_ops.CorrelationParams(kernel_size=1, max_displacement=20, stride1=1, stride2=2, padding=20)


def time_epilogue(batch, dtype):
    """(kept config, ms with stores, ms without) for one dtype."""
    first, second = (torch.randn(batch, 256, 32, 96, device="cuda", dtype=dtype)
                     .contiguous(memory_format=torch.channels_last) for _ in range(2))
    reference = distancenet_ops.correlation(first, second, kernel_size=1, max_displacement=20, stride1=1,
                                            stride2=2, padding=20, backend="triton")  # tunes
    kernel = triton_correlation._correlation_forward_tma_kernel
    config = kernel.best_config
    geometry, step, h_step = triton_correlation._geometry(FLOWNETC)
    precision = triton_correlation.dot_precision(dtype)
    low1, low2 = first, second
    if precision == "presplit":
        (first, low1), (second, low2) = (triton_correlation._split_tf32(t) for t in (first, second))
    _, channels, height, width = first.shape
    out_h, out_w = reference.shape[2:]
    target = torch.empty_like(reference)
    grid = (batch * step * triton.cdiv(triton.cdiv(out_h, step), config.kwargs["BLOCK_Y"]),
            step * triton.cdiv(triton.cdiv(out_w, step), config.kwargs["BLOCK_X"]))
    triton_correlation._ensure_allocator()

    def launch(store):
        kernel.fn[grid](first, second, low1, low2, target, 1.0 / channels, batch, channels, height, width, out_h,
                        out_w, *target.stride(), G=step, HSTEP=h_step, PRECISION=precision, STORE=store,
                        **geometry, **config.all_kwargs())

    target.fill_(float("nan"))
    launch(True)
    torch.cuda.synchronize()
    torch.testing.assert_close(target, reference, rtol=0, atol=0)  # the raw launch is the op's kernel
    times = [triton.testing.do_bench(lambda: launch(store), warmup=25, rep=200, return_mode="median")
             for store in (True, False)]
    return config, times


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=36)
    parser.add_argument("--dtypes", default="float32,bfloat16")
    args = parser.parse_args(argv)
    triton_correlation.FORWARD_MODE = "tma"
    print(torch.cuda.get_device_name(), "torch", torch.__version__, "triton", triton.__version__)
    for name in args.dtypes.split(","):
        config, (stores, without) = time_epilogue(args.batch, getattr(torch, name))
        print(f"{name:9} batch {args.batch}  {config}\n"
              f"    band stores {stores:.3f} ms   none {without:.3f} ms   epilogue share {1 - without / stores:.0%}")


if __name__ == "__main__":
    main()
