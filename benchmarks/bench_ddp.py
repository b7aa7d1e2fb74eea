"""DDP scaling of DistanceNet's training step: the `paper` preset (or any preset) on N processes, the same
effective batch of 512 windows throughout.

    torchrun --nproc_per_node=N benchmarks/bench_ddp.py [--steps 6] [--micro-batch 16] [--amp bf16]
    python benchmarks/bench_ddp.py ...            (no torchrun: world size 1)

Every rank builds the same model (same seed) and trains on its shard of the same global batches: window k of step
s is window (s * 512 + k) mod --pool of a pool drawn from a fixed seed, so the losses after a fixed number of steps
are comparable across world sizes (dropout is off for that reason: its masks come from each process's RNG).
Gradients are accumulated over micro-batches without synchronising (DDP's no_sync) and all-reduced once per step.
Reports, on rank 0: windows per second over the timed steps, peak GPU memory of every rank, the loss of every
step; appends one CSV row per run (world size, windows/s, losses) so that runs at N = 1, 2, 4 can be compared, and
prints the scaling efficiency against the world-size-1 row of the same configuration when that row exists.
NCCL on GPUs (NVLink multicast left off: NCCL_NVLS_ENABLE=0 is set here unless already set), gloo on the CPU.
"""

import argparse
import contextlib
import csv
import datetime
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("NCCL_NVLS_ENABLE", "0")

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
from torch import nn  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "models")]

import distancenet  # noqa: E402
from distancenet.distributed import init_from_env, shutdown  # noqa: E402

GIB = 2 ** 30
FIELDS = ["preset", "amp", "backend", "world_size", "micro_batch", "effective_batch", "steps", "windows_per_s",
          "peak_gib_per_rank", "losses", "device", "torch", "date"]


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--input-size", default=None, help="HxW override (e.g. 64x192 for a CPU check)")
    parser.add_argument("--norm", default=None, help="override the preset's normalisation layers (BatchNorm keeps "
                        "per-rank statistics, so its losses differ between world sizes; 'group' does not)")
    parser.add_argument("--effective-batch", type=int, default=512)
    parser.add_argument("--micro-batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=6, help="optimizer steps timed (after one warm-up step)")
    parser.add_argument("--amp", default="bf16", choices=["bf16", "none"])
    parser.add_argument("--backend", default="auto", help="correlation backend")
    parser.add_argument("--pool", type=int, default=32, help="distinct synthetic windows (reused cyclically)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--csv", default=str(ROOT / "benchmarks" / "results" / "ddp.csv"), help="'' for none")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.micro_batch < 1 or args.effective_batch < 1 or args.pool < 1:
        parser.error("--steps, --micro-batch, --effective-batch and --pool must be positive")
    return args


def window_pool(count, height, width, seed, device):
    """`count` random uint8 windows and distances in metres, the same on every rank."""
    generator = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (count, 10, 3, height, width), dtype=torch.uint8, generator=generator)
    distances = torch.rand(count, generator=generator, dtype=torch.float64) * 14.0
    return frames.to(device), distances.float().to(device)


def run(args):
    info = init_from_env(args.device)
    device = info.device
    if args.effective_batch % info.world_size:
        raise SystemExit(f"--effective-batch {args.effective_batch} is not divisible by {info.world_size} ranks")
    per_rank = args.effective_batch // info.world_size
    micro = min(args.micro_batch, per_rank)
    if per_rank % micro:
        raise SystemExit(f"--micro-batch {micro} does not divide the per-rank batch {per_rank}")
    overrides = {"dropout": 0.0, "corr_backend": args.backend}
    if args.norm:
        overrides["norm"] = args.norm
    if args.input_size:
        height, width = (int(v) for v in args.input_size.lower().split("x"))
        overrides["input_size"] = [height, width]
    torch.manual_seed(args.seed)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    with torch.device(device):
        model = distancenet.build_model(args.preset, **overrides)
    model.train()
    ddp = model
    if info.enabled:
        ddp = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trainable, lr=1e-4, weight_decay=1e-3, fused=device.type == "cuda")
    lstm_parameters = [p for p in model.rnn.parameters() if p.requires_grad]
    height, width = model.input_size
    pool_frames, pool_distances = window_pool(args.pool, height, width, args.seed, device)
    autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if args.amp == "bf16"
                else contextlib.nullcontext())

    def step(index):
        """One optimizer step over the global batch `index`; returns its mean loss over all ranks' windows."""
        first = index * args.effective_batch + info.rank * per_rank
        loss_sum = torch.zeros((), device=device, dtype=torch.float64)
        for start in range(0, per_rank, micro):
            rows = torch.arange(first + start, first + start + micro, device=device) % args.pool
            frames = model.normalize(pool_frames[rows])
            last = start + micro >= per_rank
            with (contextlib.nullcontext() if last or not info.enabled else ddp.no_sync()):
                with autocast:
                    logits = ddp(frames)
                loss = model.loss(logits.float(), pool_distances[rows])
                # DDP averages gradients over ranks: scale so that the step's gradient is the mean over all windows
                (loss * (micro / per_rank)).backward()
            loss_sum += loss.detach().double() * micro
        nn.utils.clip_grad_norm_(lstm_parameters, 1.0)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if info.enabled:
            dist.all_reduce(loss_sum)
        return (loss_sum / args.effective_batch).item()

    def synchronize():
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if info.enabled:
            dist.barrier()

    losses = [step(0)]  # warm-up: cuDNN autotuning, allocator, Triton autotuning
    synchronize()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    start = time.perf_counter()
    for index in range(1, args.steps + 1):
        losses.append(step(index))
    synchronize()
    seconds = time.perf_counter() - start
    peak = torch.cuda.max_memory_allocated(device) / GIB if device.type == "cuda" else float("nan")
    peaks = [peak]
    if info.enabled:
        peaks = [None] * info.world_size
        dist.all_gather_object(peaks, peak)
    result = dict(preset=args.preset if not args.input_size else f"{args.preset}@{args.input_size}", amp=args.amp,
                  backend=model.encoder.correlation.backend, world_size=info.world_size, micro_batch=micro,
                  effective_batch=args.effective_batch, steps=args.steps,
                  windows_per_s=args.steps * args.effective_batch / seconds,
                  peak_gib_per_rank=[round(p, 2) for p in peaks], losses=[round(v, 6) for v in losses],
                  device=torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
                  torch=torch.__version__, date=datetime.datetime.now().isoformat(timespec="seconds"))
    # Free DDP's reducer while the process group lives: released after destroy_process_group, gloo's destructor
    # joins a worker thread that waits for the GIL this thread holds (a hang at exit).
    del ddp, model, optimizer
    shutdown()
    return result, info


def report(result, csv_path):
    print(f"world size {result['world_size']}: {result['windows_per_s']:.1f} windows/s "
          f"({result['preset']}, {result['amp']}, micro-batch {result['micro_batch']}, effective "
          f"{result['effective_batch']}), peak GiB per rank {result['peak_gib_per_rank']}, "
          f"losses {result['losses']}", flush=True)
    if not csv_path:
        return
    path = Path(csv_path)
    same = lambda row: all(str(row[k]) == str(result[k]) for k in ("preset", "amp", "backend", "effective_batch",
                                                                   "device"))
    previous = list(csv.DictReader(path.open())) if path.exists() else []
    single = [row for row in previous if same(row) and row["world_size"] == "1"]
    if single and result["world_size"] > 1:
        base = float(single[-1]["windows_per_s"])
        efficiency = result["windows_per_s"] / (base * result["world_size"])
        print(f"scaling efficiency against world size 1 ({base:.1f} windows/s): {100 * efficiency:.1f}%; loss "
              f"after {result['steps']} steps {result['losses'][-1]} vs {single[-1]['losses']}")
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = previous + [{k: result[k] for k in FIELDS}]
    temporary = path.with_suffix(path.suffix + ".tmp")
    with temporary.open("w", newline="") as handle:  # written whole, then renamed: never half a file
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(temporary, path)


def main(argv=None):
    args = parse_args(argv)
    result, info = run(args)
    if info.is_main:
        report(result, args.csv)
    return result


if __name__ == "__main__":
    main()
