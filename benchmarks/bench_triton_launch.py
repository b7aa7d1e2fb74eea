"""What one launch of a Triton kernel costs the host, layer by layer, for the triton backend's smallest kernel (the
channels-last pair copy at 1x16x8x12): Triton's own `kernel[grid](...)`, the backend's cached launch
(LaunchCache.launch), the `CompiledKernel[grid](...)` it ends in, and the driver's launcher called directly, beside
one `torch.empty` and the whole `_tiled_copy` call around the launch. bench_overhead.py times whole op calls; this
tells which layer of a launch the rest of their host time is in.

    python benchmarks/bench_triton_launch.py            # on a GPU
"""

import argparse
import statistics
import time

import torch


def per_call_us(fn, calls, rounds):
    """Median microseconds a call over rounds of `calls` back-to-back calls, synchronised between rounds."""
    times = []
    for _ in range(rounds):
        torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls)
        torch.cuda.synchronize()
    return statistics.median(times) * 1e6


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=15)
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        raise SystemExit("bench_triton_launch.py: needs a CUDA device")
    import triton
    from triton import knobs
    from distancenet_ops.triton import correlation as tc
    from distancenet_ops.triton.launcher import LaunchCache

    source = torch.randn(1, 16, 8, 12, device="cuda")
    outs = [torch.empty_like(source, memory_format=torch.channels_last) for _ in range(2)]
    kernel = tc._correlation_channels_last_pair_kernel
    rows, columns = 16, 8 * 12
    grid = (1, 2)
    launch_args = (source, outs[0], source, outs[1], rows, columns)
    meta = dict(BLOCK_C=tc._TRANSPOSE_BLOCK, BLOCK_P=tc._TRANSPOSE_BLOCK)
    compiled = kernel[grid](*launch_args, **meta)
    full = launch_args + (meta["BLOCK_C"], meta["BLOCK_P"])
    cache = LaunchCache()
    cache.launch(kernel, grid, launch_args, meta)
    cache.remember(kernel, launch_args, meta, compiled)
    assert cache.launch(kernel, grid, launch_args, meta), "the cache did not take the pair copy's launch"
    stream = triton.runtime.driver.active.get_current_stream(torch.cuda.current_device())
    run = compiled.run  # the driver's launcher (CudaLauncher)
    hooks = knobs.runtime.launch_enter_hook, knobs.runtime.launch_exit_hook

    layers = {
        "kernel[grid](...) (Triton's launch path)": lambda: kernel[grid](*launch_args, **meta),
        "LaunchCache.launch": lambda: cache.launch(kernel, grid, launch_args, meta),
        "LaunchCache key alone": lambda: cache._key(kernel, launch_args, meta),
        "CompiledKernel[grid](...)": lambda: compiled[(1, 2, 1)](*full, stream=stream),
        "launcher, no launch metadata": lambda: run(1, 2, 1, stream, compiled.function, compiled.packed_metadata,
                                                    None, *hooks, *full),
        "torch.empty_like (channels-last)": lambda: torch.empty_like(source, memory_format=torch.channels_last),
        "_tiled_copy (two empties + a launch)": lambda: tc._tiled_copy((source, source), True),
    }
    print(f"device: {torch.cuda.get_device_name()}; torch {torch.__version__}; triton {triton.__version__}; "
          f"{args.calls} calls a round, {args.rounds} rounds")
    print(f"{'layer':45} {'host us/call':>13}")
    from torch._library.triton import set_wrap_triton_enabled
    with torch.cuda.device(source.device), set_wrap_triton_enabled(False):  # (as inside the op: launches run)
        for _ in range(20):
            for fn in layers.values():
                fn()
        for name, fn in layers.items():
            print(f"{name:45} {per_call_us(fn, args.calls, args.rounds):13.1f}", flush=True)


if __name__ == "__main__":
    main()
