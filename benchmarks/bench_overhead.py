"""What one correlation call costs the host, per backend: the Python, dispatch and launch work before the GPU has
anything to do. bench_correlation.py times forward passes with triton.testing.do_bench, whose cache flush between
calls gives the host time to run ahead, but a forward+backward one call at a time, where a host slower than the
GPU shows as GPU time; this measures the host side alone, at a shape too small for the kernels to matter.

    python benchmarks/bench_overhead.py --device cuda                  # cuda, triton, torch
    python benchmarks/bench_overhead.py --device cuda --profile triton # and where the triton call spends it
    python benchmarks/bench_overhead.py --device cuda --backends triton[op],triton[cached],triton
                                                    # the triton backend's eager modes (EAGER) side by side

Reports, per backend and pass (forward; forward recording the autograd graph; autograd's backward over a retained
graph; forward+backward through autograd; and the backward op called directly, on this thread and on another), the
median host time per call over rounds of --calls calls enqueued without a synchronisation (what a training loop
feels while the GPU keeps up), and the median latency of one call followed by a synchronisation.
"""

import argparse
import cProfile
import io
import pstats
import queue
import statistics
import threading
import time

import torch

import distancenet_ops
from bench_correlation import DEFAULT_TRITON_EAGER, FLOWNETC, split_variant


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    parser.add_argument("--backends", default=None, help="comma-separated (default: every available one); "
                        "triton[MODE] runs the triton backend in eager mode MODE (direct, cached, op)")
    parser.add_argument("--shape", default="1x16x8x12", help="BxCxHxW of the inputs, small on purpose")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    parser.add_argument("--calls", type=int, default=50, help="calls a round (keep the GPU's launch queue unfilled)")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--profile", default="", help="comma-separated backends to run under cProfile too")
    parser.add_argument("--trace", default="", help="comma-separated backends whose forward+backward calls "
                        "torch.profiler breaks down by operator (host time, every thread, C++ included)")
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is visible")
    try:
        args.shape = tuple(int(n) for n in args.shape.split("x"))
        assert len(args.shape) == 4 and all(n > 0 for n in args.shape)
    except (ValueError, AssertionError):
        parser.error(f"--shape must be four positive integers joined by x, got {args.shape!r}")
    if args.calls < 1 or args.rounds < 1:
        parser.error("--calls and --rounds must be positive")
    return args


# the op each backend's backward calls, timed on its own by pass "backward op" (torch's backward is autograd's)
BACKWARD_OPS = {"cpu": "correlation_backward", "cuda": "correlation_backward",
                "triton": "correlation_triton_backward"}
# Autograd runs a CUDA graph's backward on a thread of its own; "backward op, worker thread" runs the op on a
# persistent worker thread (a queue hands each call over and back) to tell what that thread costs from what the
# autograd engine itself adds.
# "forward, graph recorded" and "backward by autograd" split forward+backward: the first builds (and frees) the
# autograd graph, the second runs the engine over one retained graph.
PASSES = ("forward", "forward, graph recorded", "backward by autograd", "forward+backward", "backward op",
          "backward op, worker thread")
GRAPH_PASSES = ("forward, graph recorded", "backward by autograd", "forward+backward")  # inputs that need grad


class Worker:
    """A daemon thread that runs the functions handed to run(), one at a time, while the caller waits."""

    def __init__(self):
        self.tasks, self.done = queue.Queue(), queue.Queue()
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self):
        while True:
            self.tasks.get()()
            self.done.put(None)

    def run(self, fn):
        self.tasks.put(fn)
        self.done.get()


def use_variant(name):
    """Put the triton backend in the eager mode the name asks for (its default otherwise)."""
    backend, variant = split_variant(name)
    if backend != "triton":
        return
    from distancenet_ops.triton import correlation as triton_correlation
    if variant is not None and variant not in triton_correlation.EAGER_MODES:
        raise SystemExit(f"--backends: {name}: the triton eager mode must be one of "
                         f"{triton_correlation.EAGER_MODES}")
    triton_correlation.EAGER = variant or DEFAULT_TRITON_EAGER


def make_call(name, pass_name, shape, dtype, device):
    backend = split_variant(name)[0]
    use_variant(name)
    input1, input2 = (torch.randn(shape, device=device, dtype=dtype, requires_grad=pass_name in GRAPH_PASSES)
                      for _ in range(2))

    def forward():
        return distancenet_ops.correlation(input1, input2, **FLOWNETC, backend=backend)

    if pass_name.startswith("backward op"):
        op = getattr(torch.ops.distancenet_ops, BACKWARD_OPS[backend])
        grad = torch.ones_like(forward())
        params = distancenet_ops.CorrelationParams(**FLOWNETC).as_args()

        def call():
            op(grad, input1, input2, *params)
        if pass_name.endswith("worker thread"):
            worker, direct = Worker(), call

            def call():
                worker.run(direct)
    elif pass_name == "forward":
        def call():
            with torch.no_grad():
                forward()
    elif pass_name == "forward, graph recorded":
        call = forward
    elif pass_name == "backward by autograd":
        output = forward()
        grad = torch.ones_like(output)

        def call():
            torch.autograd.grad(output, (input1, input2), grad, retain_graph=True)
    else:
        grad = torch.ones_like(forward())

        def call():
            torch.autograd.grad(forward(), (input1, input2), grad)
    return call


def synchronize(device):
    if device == "cuda":
        torch.cuda.synchronize()


def host_time(call, device, calls, rounds):
    """Median seconds a call spends on the host, calls enqueued back to back."""
    times = []
    for _ in range(rounds):
        synchronize(device)
        start = time.perf_counter()
        for _ in range(calls):
            call()
        times.append((time.perf_counter() - start) / calls)
        synchronize(device)
    return statistics.median(times)


def latency(call, device, rounds):
    """Median seconds of a call and the synchronisation after it."""
    times = []
    for _ in range(rounds * 3):
        synchronize(device)
        start = time.perf_counter()
        call()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def profile(call, calls, top=25):
    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(calls):
        call()
    profiler.disable()
    text = io.StringIO()
    pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(top)
    return text.getvalue()


def trace(call, calls, device, top=25):
    activities = [torch.profiler.ProfilerActivity.CPU]
    with torch.profiler.profile(activities=activities) as profiler:
        for _ in range(calls):
            call()
        synchronize(device)
    return profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=top)


def main(argv=None):
    args = parse_args(argv)
    dtype = getattr(torch, args.dtype)
    available = [name for name, info in distancenet_ops.available_backends().items()
                 if info["available"] and (args.device in info["devices"] or "any" in info["devices"])]
    backends = args.backends.split(",") if args.backends else available
    missing = [name for name in backends if split_variant(name)[0] not in available]
    if missing:
        raise SystemExit(f"--backends: not available on {args.device}: {', '.join(missing)} "
                         f"(available: {', '.join(available)})")
    device_name = torch.cuda.get_device_name() if args.device == "cuda" else "cpu"
    print(f"device: {device_name}; torch {torch.__version__}; shape {'x'.join(map(str, args.shape))} {args.dtype}; "
          f"{args.calls} calls a round, {args.rounds} rounds")
    print(f"{'backend':15} {'pass':27} {'host us/call':>13} {'latency us':>11}")
    for backend in backends:
        for pass_name in PASSES:
            if pass_name.startswith("backward op") and split_variant(backend)[0] not in BACKWARD_OPS:
                continue
            call = make_call(backend, pass_name, args.shape, dtype, args.device)
            for _ in range(5):  # compiles, tunes, caches
                call()
            synchronize(args.device)
            host = host_time(call, args.device, args.calls, args.rounds)
            wait = latency(call, args.device, args.rounds)
            print(f"{backend:15} {pass_name:27} {host * 1e6:13.1f} {wait * 1e6:11.1f}", flush=True)
            if backend in args.profile.split(","):
                print(profile(call, args.calls), flush=True)
            if backend in args.trace.split(",") and pass_name == "forward+backward":
                print(trace(call, args.calls, args.device), flush=True)
    use_variant("triton")  # (back to the default mode)


if __name__ == "__main__":
    main()
