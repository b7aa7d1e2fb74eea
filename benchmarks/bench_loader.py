"""Windows per second that make_loader delivers from a 768x256 frame cache, for 0, 1, 2, ... workers.

    python benchmarks/bench_loader.py                      # synthesises a random-frame cache in a temp folder
    python benchmarks/bench_loader.py --cache CACHE --sequences 00 02
    python benchmarks/bench_loader.py --workers 0 1 2 --batch-size 16 --flip-prob 0.5 --contiguous

Prints a table and appends one row per configuration to benchmarks/results/loader.csv (CPU model, cores,
workers, batch size, sampler, windows/s, GB/s, windows per CPU second, load average). The clock starts after the first batches (worker start-up
and first page faults excluded) and stops when the last batch is in the main process, as training sees it.
A window is T x 3 x H x W uint8 (10 x 3 x 256 x 768 = 5.9 MB): the rate is bound by memory copies, one from
the page cache into the batch in shared memory, plus the flip's copy for flipped windows.
"""

import argparse
import csv
import io
import os
import platform
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "models"))  # run from a checkout without install

from distancenet.data import (DeviceWindowLoader, EpochShuffleSampler, WindowDataset, make_loader,  # noqa: E402
                              open_cache, write_cache)
from bench_correlation import git_sha  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

RESULTS = Path(__file__).resolve().parent / "results" / "loader.csv"
FIELDS = ["date", "git_sha", "cpu", "cores", "torch", "workers", "batch_size", "sampler", "flip_prob", "window",
          "height", "width", "windows", "seconds", "windows_per_s", "gb_per_s", "cpu_seconds", "windows_per_cpu_s",
          "load_avg", "to_device"]


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def synthesise_cache(out, sequences, frames, size, seed=0):
    """Random frames at the model size written straight into a cache (no PNG decoding: that is prepare's cost,
    paid once, not the loader's); poses at 1 m a frame so every window has a distance."""
    rng = np.random.default_rng(seed)
    width, height = size
    arrays, poses = {}, {}
    for i in range(sequences):
        name = f"{i:02d}"
        arrays[name] = rng.integers(0, 256, (frames, 3, height, width), dtype=np.uint8)
        pose = np.tile(np.eye(3, 4), (frames, 1, 1))
        pose[:, 2, 3] = np.arange(frames, dtype=np.float64)
        poses[name] = pose
    return write_cache(out, arrays, poses)


def measure_on_device(dataset, batch_size, seed, batches, warmup, device):
    """windows/s of DeviceWindowLoader: random windows gathered from the frames held in `device` memory."""
    loader = DeviceWindowLoader(dataset, batch_size, sampler=EpochShuffleSampler(len(dataset), seed), device=device,
                                drop_last=True)
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda device: None)
    iterator = iter(loader)
    for _ in range(warmup):
        next(iterator)
    sync(device)
    windows, start = 0, time.perf_counter()
    for _ in range(batches):
        windows += len(next(iterator)["distance"])
    sync(device)
    return windows, time.perf_counter() - start


def measure(dataset, workers, batch_size, seed, contiguous, batches, warmup, to_device=None):
    loader = make_loader(dataset, batch_size=batch_size, shuffle=True, workers=workers, seed=seed,
                         contiguous=contiguous, drop_last=True)
    if len(loader) < warmup + batches:
        raise SystemExit(f"bench_loader: the cache gives {len(loader)} batches of {batch_size}, fewer than "
                         f"--warmup {warmup} + --batches {batches}; use more --frames or fewer --batches")
    iterator = iter(loader)
    for _ in range(warmup):
        next(iterator)
    # CPU seconds of the main process and the workers: on a shared machine the wall clock measures the
    # neighbours too, while windows per CPU second is what a dedicated core delivers (if memory keeps up).
    pids = [worker.pid for worker in getattr(iterator, "_workers", [])]
    windows = 0
    cpu_start = time.process_time() + sum(process_cpu_seconds(pid) for pid in pids)
    start = time.perf_counter()
    for _ in range(batches):
        batch = next(iterator)
        if to_device:  # as training does: from the pinned batch, asynchronously
            batch["frames"].to(to_device, non_blocking=True)
        windows += len(batch["distance"])
    if to_device:
        torch.cuda.synchronize(to_device)
    seconds = time.perf_counter() - start
    cpu_seconds = time.process_time() + sum(process_cpu_seconds(pid) for pid in pids) - cpu_start
    del iterator, loader  # stop the persistent workers before the next configuration
    return windows, seconds, cpu_seconds


def process_cpu_seconds(pid):
    """User + system CPU time of a process from /proc (Linux); 0 where unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def append_rows(rows):
    """Append to the CSV by rewriting it whole to a temporary file and renaming: never a half-written row. Rows
    written before a column was added keep their values under the current header (the new column left empty)."""
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    old_rows = []
    if RESULTS.exists():
        with RESULTS.open(newline="") as handle:
            old_rows = list(csv.DictReader(handle))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=FIELDS, restval="")
    writer.writeheader()
    writer.writerows([{key: row.get(key, "") for key in FIELDS} for row in old_rows] + rows)
    tmp = RESULTS.with_name(f".{RESULTS.name}.tmp-{os.getpid()}")
    tmp.write_text(buffer.getvalue())
    os.replace(tmp, RESULTS)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", help="an existing cache (default: synthesise one in a temporary folder)")
    parser.add_argument("--sequences", nargs="+", help="sequences of --cache to read (default: all)")
    parser.add_argument("--frames", type=int, default=300, help="frames per synthetic sequence")
    parser.add_argument("--synthetic-sequences", type=int, default=2)
    parser.add_argument("--size", default="768x256", help="W x H of synthetic frames")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--flip-prob", type=float, default=0.5, help="0.5 as in the training configs")
    parser.add_argument("--contiguous", action="store_true", help="ContiguousBatchSampler instead of random")
    parser.add_argument("--batches", type=int, default=20, help="timed batches per configuration")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--to-device", metavar="DEVICE",
                        help="also copy every batch to this device (e.g. cuda) from pinned memory, as training does")
    parser.add_argument("--on-device", metavar="DEVICE",
                        help="also time DeviceWindowLoader (frames held in this GPU's memory, data_on_device)")
    parser.add_argument("--no-csv", action="store_true", help="print only")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench_loader-") as scratch:
        if args.cache:
            cache = open_cache(args.cache)
        else:
            width, height = (int(v) for v in args.size.lower().split("x"))
            cache = open_cache(synthesise_cache(Path(scratch) / "cache", args.synthetic_sequences, args.frames,
                                                (width, height), args.seed))
        dataset = WindowDataset(cache, args.sequences or cache.sequences, window=args.window,
                                flip_prob=args.flip_prob, seed=args.seed)
        width, height = cache.size
        window_bytes = args.window * 3 * height * width
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        common = dict(date=datetime.now(timezone.utc).isoformat(timespec="seconds"), git_sha=git_sha(),
                      cpu=cpu_model(), cores=cores, torch=torch.__version__, batch_size=args.batch_size,
                      sampler="contiguous" if args.contiguous else "random", flip_prob=args.flip_prob,
                      window=args.window, height=height, width=width)
        print(f"loader: {len(dataset)} windows of {args.window}x3x{height}x{width} uint8 "
              f"({window_bytes / 1e6:.1f} MB), batch {args.batch_size}, {common['sampler']} batches, flip_prob "
              f"{args.flip_prob}, {cores} cores ({common['cpu']})"
              + (f", each batch copied to {args.to_device}" if args.to_device else ""))
        print(f"{'workers':>7} {'windows/s':>10} {'GB/s':>7} {'windows/cpu-s':>14} {'load avg':>9}")
        rows = []
        for workers in args.workers:
            windows, seconds, cpu_seconds = measure(dataset, workers, args.batch_size, args.seed, args.contiguous,
                                                    args.batches, args.warmup, args.to_device)
            rate = windows / seconds
            per_cpu = windows / cpu_seconds if cpu_seconds > 0 else float("nan")
            rows.append(dict(common, workers=workers, windows=windows, seconds=round(seconds, 4),
                             windows_per_s=round(rate, 1), gb_per_s=round(rate * window_bytes / 1e9, 3),
                             cpu_seconds=round(cpu_seconds, 3), windows_per_cpu_s=round(per_cpu, 1),
                             load_avg=round(os.getloadavg()[0], 2), to_device=args.to_device or ""))
            print(f"{workers:>7} {rate:>10.1f} {rate * window_bytes / 1e9:>7.2f} {per_cpu:>14.1f} "
                  f"{os.getloadavg()[0]:>9.2f}")
        if args.on_device:
            windows, seconds = measure_on_device(dataset, args.batch_size, args.seed, args.batches, args.warmup,
                                                 args.on_device)
            rate = windows / seconds
            print(f"frames held in {args.on_device} memory ({DeviceWindowLoader.frame_bytes(dataset) / 1e9:.1f} GB), "
                  f"windows gathered there: {rate:.0f} windows/s ({rate * window_bytes / 1e9:.1f} GB/s of windows)")
    best = max(rows, key=lambda row: row["windows_per_cpu_s"] if row["workers"] else 0)
    per_core = best["windows_per_cpu_s"]
    print(f"per core: {per_core:.0f} windows per CPU second ({best['workers']} workers, main process included); "
          f"linear extrapolation to 16 cores, an assumption that memory bandwidth keeps up "
          f"({16 * per_core * window_bytes / 1e9:.0f} GB/s of copies): {16 * per_core:.0f} windows/s")
    if not args.no_csv:
        append_rows(rows)
        root = Path(__file__).resolve().parents[1]
        shown = RESULTS.relative_to(root) if RESULTS.is_relative_to(root) else RESULTS
        print(f"appended {len(rows)} rows to {shown}")


if __name__ == "__main__":
    main()
