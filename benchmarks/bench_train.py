"""Training-step benchmark of DistanceNet's `paper` preset at KITTI scale (768x256, 10 frames, 2x BiLSTM-800,
focal loss with class-balance weights, Adam, gradient accumulation to 512 windows).

Times the step that distancenet.train runs (normalise uint8 frames on the GPU, forward under autocast, focal loss
in float32, backward; per 512 windows: clip the LSTM gradients to 1, Adam step) on random windows of the right
shape already on the GPU (the loader is measured by benchmarks/bench_loader.py), for
- the plain-PyTorch baseline: `torch` correlation backend, float32, conv1..conv3 run on both images of every pair,
  frozen layers only marked requires_grad=False;
- ours: shared trunk, frozen prefix without autograd, each compiled correlation backend, float32 and bf16 autocast,
  with and without channels_last;
and reports windows per second (micro-step time per window + optimizer step / 512), peak GPU memory, the largest
micro-batch that fits under a 12 GiB cap (Titan Xp class), a breakdown of one step (trunk, correlation, conv3_1..6,
LSTM, optimizer) and the optimizer variants (for-loop, foreach, fused Adam). Prints a table, appends CSV rows.

    python benchmarks/bench_train.py [--micro-batch 16] [--csv benchmarks/results/train.csv] [--quick]
    python benchmarks/bench_train.py --device cpu --preset tiny --micro-batch 2 --repeats 1   # smoke run (CI)
"""

import argparse
import contextlib
import csv
import datetime
import os
import sys
import time
from pathlib import Path

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "models")]

import distancenet  # noqa: E402
import distancenet_ops  # noqa: E402
from distancenet.losses import class_balance_weights  # noqa: E402
from bench_correlation import git_sha  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

EFFECTIVE_BATCH = 512
GIB = 2 ** 30


DEVICE = "cuda"  # set by main(); "cpu" runs the same code at a small preset as a smoke test (CI)


def median_ms(fn, repeats):
    """Median milliseconds of fn() over `repeats` runs, timed with CUDA events (a wall clock on the CPU)."""
    times = []
    for _ in range(repeats):
        if DEVICE != "cuda":
            start = time.perf_counter()
            fn()
            times.append(1000.0 * (time.perf_counter() - start))
            continue
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        times.append(start.elapsed_time(end))
    times.sort()
    return times[len(times) // 2]


def synchronize():
    if DEVICE == "cuda":
        torch.cuda.synchronize()


def peak_gib():
    return torch.cuda.max_memory_allocated() / GIB if DEVICE == "cuda" else float("nan")


def reset_memory():
    if DEVICE == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


class Step:
    """distancenet.train's micro-step and optimizer step for one model configuration."""

    def __init__(self, model, amp, naive, optimizer_kind="fused"):
        self.model, self.amp, self.naive = model, amp, naive
        trainable = [p for p in model.parameters() if p.requires_grad]
        kwargs = {"fused": True} if optimizer_kind == "fused" else {"foreach": optimizer_kind == "foreach"}
        self.optimizer = torch.optim.Adam(trainable, lr=1e-4, betas=(0.9, 0.999), weight_decay=1e-3, **kwargs)
        self.lstm_parameters = [p for p in model.rnn.parameters() if p.requires_grad]
        # class-balance reference: a plausible KITTI distance distribution (0..15 m)
        self.reference = torch.rand(4096, dtype=torch.float64) * 14.0

    def micro(self, frames_uint8, distances):
        """One micro-step from uint8 frames, or from cached prefix features when given a FeatureBank's gather."""
        batch = {"features": frames_uint8()} if callable(frames_uint8) else {"frames": frames_uint8}
        inputs = self.model.batch_inputs(batch)  # as distancenet.train maps a loader batch
        device = next(iter(inputs.values())).device
        # as in distancenet.train: weights from the loader's CPU distances, then both moved to the GPU
        weights = class_balance_weights(distances.double(), reference=self.reference).to(device)
        distances = distances.to(device, non_blocking=True)
        with autocast(self.amp):
            logits = self.model(naive=self.naive, **inputs)
        loss = self.model.loss(logits.float(), distances, weights=weights)
        (loss * (len(distances) / EFFECTIVE_BATCH)).backward()
        return loss

    def optimizer_step(self):
        nn.utils.clip_grad_norm_(self.lstm_parameters, 1.0)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=False)  # keep the grads allocated: the next micro-step reuses them


def autocast(amp):
    return torch.autocast(DEVICE, dtype=torch.bfloat16) if amp == "bf16" else contextlib.nullcontext()


def random_windows(count, micro, height, width, device):
    """`count` rotating micro-batches of random uint8 windows (never zeros: they run faster than real data)."""
    return [(torch.randint(0, 256, (micro, 10, 3, height, width), dtype=torch.uint8, device=device),
             torch.rand(micro) * 14.0) for _ in range(count)]


class FeatureBank:
    """Stands in for distancenet.feature_cache.FrozenFeatureCache in the timing: `pairs` random pairs' features
    of the frozen prefix, stored as the cache stores them (the encoder's layout, the prefix's dtype), and a
    gather of a micro-batch's 9 pairs per window from random positions and flips, as its gather() does."""

    def __init__(self, model, amp, micro, pairs=1024):
        height, width = model.input_size
        with torch.no_grad(), autocast(amp):
            sample = model.encoder.pair_features(model.normalize(random_windows(1, 1, height, width, DEVICE)[0][0][:, :2]),
                                                 last=model.encoder.cacheable_layer())
        channels, h, w = sample.shape[1:]
        shape = (2, pairs, h, w, channels) if model.encoder.channels_last else (2, pairs, channels, h, w)
        self.features = torch.randn(shape, device=DEVICE).to(sample.dtype)
        self.channels_last, self.micro, self.pairs = model.encoder.channels_last, micro, pairs

    def gather(self):
        first = torch.randint(0, self.pairs - 9, (self.micro, 1), device=DEVICE)
        pairs = (first + torch.arange(9, device=DEVICE)).flatten()
        flips = torch.randint(0, 2, (self.micro, 1), device=DEVICE).expand(-1, 9).flatten()
        out = self.features[flips, pairs]
        return out.permute(0, 3, 1, 2) if self.channels_last else out


def cache_build_pairs_per_s(model, amp, repeats, chunk=32):
    """Pairs per second through the frozen prefix as FrozenFeatureCache builds it: chunk + 1 consecutive frames of
    one sequence at a time, both flips, no grad."""
    height, width = model.input_size
    frames = torch.randint(0, 256, (chunk + 1, 3, height, width), dtype=torch.uint8, device=DEVICE)
    last = model.encoder.cacheable_layer()

    def build():
        with torch.no_grad(), autocast(amp):
            block = model.normalize(frames)
            for images in (block, block.flip(-1)):
                model.encoder.pair_features(images[None], last=last)
    build()
    return 2 * chunk / (median_ms(build, repeats) / 1000.0)


def measure(model, amp, naive, micro, repeats, optimizer_kind="fused", cached=False):
    """windows/s and peak memory of the training step at this micro-batch (cached: from cached prefix features,
    as distancenet.train with feature_cache on; the peak then leaves out the cache itself)."""
    reset_memory()
    step = Step(model, amp, naive, optimizer_kind)
    height, width = model.input_size
    if cached:
        bank = FeatureBank(model, amp, micro)
        batches = [(bank.gather, torch.rand(micro) * 14.0) for _ in range(2)]
        bank_gib = bank.features.nbytes / GIB
    else:
        batches = random_windows(2, micro, height, width, DEVICE)
    for i in range(2):  # warm-up: cuDNN autotuning, allocator, Triton autotune
        step.micro(*batches[i % 2])
    step.optimizer_step()
    synchronize()
    state = {"i": 0}

    def one_micro():
        step.micro(*batches[state["i"] % 2])
        state["i"] += 1
    micro_ms = median_ms(one_micro, repeats)
    optimizer_ms = median_ms(step.optimizer_step, 3)
    per_window_ms = micro_ms / micro + optimizer_ms / EFFECTIVE_BATCH
    peak = peak_gib() - (bank_gib if cached else 0.0)
    del step, batches
    model.zero_grad(set_to_none=True)
    return {"micro_ms": micro_ms, "optimizer_ms": optimizer_ms, "windows_per_s": 1000.0 / per_window_ms,
            "peak_gib": peak}


def breakdown(model, amp, micro, repeats):
    """Where one micro-step's time goes, each part timed alone (ms per micro-batch)."""
    height, width = model.input_size
    encoder = model.encoder
    frames = model.normalize(random_windows(1, micro, height, width, DEVICE)[0][0])
    parts = {}
    with torch.no_grad(), autocast(amp):
        flat = frames.flatten(0, 1)
        if encoder.channels_last:
            flat = flat.contiguous(memory_format=torch.channels_last)
        parts["trunk conv1-3 (10 frames, no grad)"] = median_ms(
            lambda: encoder.conv3(encoder.conv2(encoder.conv1(flat))), repeats)
        trunk = encoder.conv3(encoder.conv2(encoder.conv1(flat))).unflatten(0, (micro, 10))
        first, second = trunk[:, :-1].flatten(0, 1).contiguous(), trunk[:, 1:].flatten(0, 1).contiguous()
        parts["correlation (9 pairs, no grad)"] = median_ms(lambda: encoder.correlation(first, second), repeats)
    features = torch.randn(micro, 9, model.rnn.lstm.input_size, device=DEVICE, requires_grad=True)

    def lstm_step():
        with autocast(amp):
            out = model.head(model.rnn(features))
        out.float().sum().backward()
    parts["LSTM + head (fwd+bwd)"] = median_ms(lstm_step, repeats)
    model.zero_grad(set_to_none=True)
    return parts


def optimizer_variants(model, repeats):
    rows = {}
    for kind in ("for-loop", "foreach", "fused"):
        step = Step(model, "none", False, kind)
        for p in step.optimizer.param_groups[0]["params"]:
            p.grad = torch.randn_like(p) * 1e-3
        step.optimizer.step()  # creates the moment buffers
        rows[kind] = median_ms(lambda: step.optimizer.step(), repeats)
        del step
        model.zero_grad(set_to_none=True)
        reset_memory()
    return rows


def largest_micro_batch(model, amp, naive, cap_gib, candidates=(64, 32, 16, 8, 4, 2, 1)):
    """The largest micro-batch (a divisor of 512) whose training step fits under cap_gib, and its speed."""
    total = torch.cuda.get_device_properties(0).total_memory
    torch.cuda.set_per_process_memory_fraction(cap_gib * GIB / total)
    try:
        for micro in candidates:
            try:
                result = measure(model, amp, naive, micro, repeats=3)
                if result["peak_gib"] <= cap_gib:
                    return micro, result
            except torch.OutOfMemoryError:
                pass
            model.zero_grad(set_to_none=True)
            torch.cuda.empty_cache()
        return None, None
    finally:
        torch.cuda.set_per_process_memory_fraction(1.0)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--micro-batch", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cap-gib", type=float, default=12.0, help="memory cap of the Titan-class run")
    parser.add_argument("--csv", default=str(ROOT / "benchmarks" / "results" / "train.csv"))
    parser.add_argument("--quick", action="store_true", help="fewer configurations")
    parser.add_argument("--device", default="cuda", choices=["cuda", "cpu"],
                        help="cpu: a smoke run of every code path (use a small --preset; times are not the point)")
    parser.add_argument("--preset", default="paper", help="model preset (distancenet.presets); paper is the benchmark")
    parser.add_argument("--no-cap", action="store_true", help="skip the runs under the memory cap")
    parser.add_argument("--freeze-prefix", action="store_true",
                        help="freeze conv1..conv3_1 as the paper preset does (for presets that train them, e.g. tiny)")
    args = parser.parse_args(argv)
    global DEVICE
    DEVICE = args.device
    if DEVICE == "cuda" and not torch.cuda.is_available():
        sys.exit("bench_train: needs a CUDA GPU (the paper preset at 768x256 is far too slow on a CPU; "
                 "--device cpu --preset tiny runs the code paths)")
    if DEVICE == "cuda":
        torch.backends.cudnn.benchmark = True
        device_name = torch.cuda.get_device_name(0)
    else:
        device_name = f"CPU ({os.cpu_count()} cores)"
    compiled = ("cuda", "triton") if DEVICE == "cuda" else ("cpu",)
    backends = [name for name in compiled if distancenet_ops.available_backends()[name]["available"]]
    with torch.device(DEVICE):
        overrides = {"frozen": distancenet.PRESETS["paper"]["frozen"]} if args.freeze_prefix else {}
        model = distancenet.build_model(args.preset, **overrides)
    flops = distancenet.model.count_flops(model)
    naive_flops = distancenet.model.count_flops(model, naive=True)
    print(f"bench_train on {device_name}, torch {torch.__version__}: {args.preset} preset, "
          f"{flops['parameters'] / 1e6:.1f} M parameters ({flops['trainable_parameters'] / 1e6:.1f} M trainable), "
          f"{(flops['forward_flops'] + flops['backward_flops']) / 1e9:.1f} GFLOP per window "
          f"(naive trunk {(naive_flops['forward_flops'] + naive_flops['backward_flops']) / 1e9:.1f})", flush=True)

    configs = [("baseline", "torch", "none", True, False)]
    for backend in backends:
        configs += [(f"ours {backend} fp32", backend, "none", False, False),
                    (f"ours {backend} fp32 NHWC", backend, "none", False, True),
                    (f"ours {backend} bf16", backend, "bf16", False, False),
                    (f"ours {backend} bf16 NHWC", backend, "bf16", False, True)]
    configs.append(("shared trunk, torch corr, bf16 NHWC", "torch", "bf16", False, True))
    if args.quick:
        configs = configs[:1] + [c for c in configs[1:] if c[1] == (backends or ["torch"])[0]]
    # From cached frozen features (feature_cache in distancenet.train): what an epoch costs once the cache is built.
    cached_labels = {f"{label}, cached prefix" for label, *_ in configs[1:] if "NHWC" in label
                     and label.startswith("ours") and model.encoder.cacheable_layer() is not None}
    configs += [(f"{label}, cached prefix", *rest) for label, *rest in configs[1:] if f"{label}, cached prefix"
                in cached_labels]

    rows, results = [], {}
    for label, backend, amp, naive, channels_last in configs:
        model.encoder.correlation.backend = backend
        model.encoder.channels_last = channels_last
        model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
        try:
            result = measure(model, amp, naive, args.micro_batch, args.repeats, cached=label in cached_labels)
        except torch.OutOfMemoryError:
            print(f"{label}: out of memory at micro-batch {args.micro_batch}")
            continue
        results[label] = result
        if label in cached_labels:
            result["build_pairs_per_s"] = cache_build_pairs_per_s(model, amp, args.repeats)
        rows.append(dict(config=label, backend=backend, amp=amp, naive_trunk=naive, channels_last=channels_last,
                         micro_batch=args.micro_batch, **result))
        print(f"{label:<38} micro-step {result['micro_ms']:8.1f} ms  opt {result['optimizer_ms']:6.1f} ms  "
              f"{result['windows_per_s']:7.1f} windows/s  peak {result['peak_gib']:5.1f} GiB", flush=True)

    baseline = results.get("baseline", {}).get("windows_per_s")
    # the step of every window (the cached rows are reported apart, below)
    best_label = max((l for l in results if l != "baseline" and l not in cached_labels),
                     key=lambda l: results[l]["windows_per_s"], default=None)
    best = next(c for c in configs if c[0] == best_label) if best_label else None
    fp32_labels = [l for l in results if "fp32" in l and l not in cached_labels]
    best_fp32 = max(fp32_labels, key=lambda l: results[l]["windows_per_s"], default=None)

    if best is not None:
        _, backend, amp, naive, channels_last = best
        model.encoder.correlation.backend = backend
        model.encoder.channels_last = channels_last
        model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
        print(f"\nbreakdown of one micro-step of {best_label} (micro-batch {args.micro_batch}):")
        parts = breakdown(model, amp, args.micro_batch, args.repeats)
        total = results[best_label]["micro_ms"]
        for name, ms in parts.items():
            print(f"  {name:<40} {ms:8.2f} ms  {100 * ms / total:5.1f}%")
        rest = total - sum(parts.values())
        print(f"  {'rest: conv_redir, conv3_1, conv4-6 fwd+bwd, loss':<40} {rest:8.2f} ms  {100 * rest / total:5.1f}%")
        opt = optimizer_variants(model, 5)
        print("Adam step over the trainable parameters (once per 512 windows): " +
              ", ".join(f"{k} {v:.1f} ms" for k, v in opt.items()) +
              f"; fused per window: {opt['fused'] / EFFECTIVE_BATCH:.3f} ms vs micro-step per window "
              f"{total / args.micro_batch:.2f} ms")
        for name, ms in list(parts.items()) + [("rest", rest)] + [(f"adam {k}", v) for k, v in opt.items()]:
            rows.append(dict(config=f"breakdown {best_label}", part=name, ms=ms, micro_batch=args.micro_batch))

        if DEVICE == "cuda":
            print(f"\nunder a {args.cap_gib:g} GiB cap (torch.cuda.set_per_process_memory_fraction):")
        for label in [best_fp32, best_label] if DEVICE == "cuda" and not args.no_cap else []:
            if label is None:
                continue
            _, backend, amp, naive, channels_last = next(c for c in configs if c[0] == label)
            model.encoder.correlation.backend = backend
            model.encoder.channels_last = channels_last
            model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
            micro, result = largest_micro_batch(model, amp, naive, args.cap_gib)
            if micro is None:
                print(f"  {label}: nothing fits")
                continue
            print(f"  {label:<36} micro-batch {micro:3d} x {EFFECTIVE_BATCH // micro} accumulation: "
                  f"{result['windows_per_s']:7.1f} windows/s, peak {result['peak_gib']:.2f} GiB")
            rows.append(dict(config=f"{label} @{args.cap_gib:g}GiB", backend=backend, amp=amp, naive_trunk=naive,
                             channels_last=channels_last, micro_batch=micro, **result))

    if baseline:
        print(f"\nbaseline {baseline:.1f} windows/s")
        for label in results:
            if label != "baseline":
                print(f"  {label:<38} {results[label]['windows_per_s'] / baseline:5.2f}x baseline")
    epoch_windows = 14800
    if best_label:
        rate = results[best_label]["windows_per_s"]
        window_flops = flops["forward_flops"] + flops["backward_flops"]
        print(f"\nbest: {best_label}: {rate:.0f} windows/s -> one paper-a epoch (~{epoch_windows} windows) "
              f"{epoch_windows / rate:.1f} s, 200 epochs {200 * epoch_windows / rate / 3600:.2f} h on {device_name}; "
              f"achieved {rate * window_flops / 1e12:.0f} TFLOP/s. Titan Xp estimate (12 TFLOP/s fp32, 40% "
              f"utilisation): {200 * epoch_windows * window_flops / (12e12 * 0.4) / 3600:.1f} h for 200 epochs")
    paper_a_pairs = 14864 - 11  # paper-a's training frames less one per sequence
    for label in sorted(cached_labels & set(results)):
        result = results[label]
        build_s = 2 * paper_a_pairs / result["build_pairs_per_s"]
        epoch_s = epoch_windows / result["windows_per_s"]
        print(f"{label}: {result['windows_per_s']:.0f} windows/s ({result['windows_per_s'] / baseline:.2f}x "
              f"baseline) -> one paper-a epoch {epoch_s:.1f} s; the cache (both flips) built once in {build_s:.1f} s "
              f"({result['build_pairs_per_s']:.0f} pairs/s): 200 epochs {(build_s + 200 * epoch_s) / 3600:.2f} h"
              if baseline else f"{label}: {result['windows_per_s']:.1f} windows/s")

    stamp = dict(device=device_name, torch=torch.__version__, cuda=torch.version.cuda, git_sha=git_sha(),
                 date=datetime.datetime.now().isoformat(timespec="seconds"))
    path = Path(args.csv)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = ["config", "backend", "amp", "naive_trunk", "channels_last", "micro_batch", "micro_ms", "optimizer_ms",
              "windows_per_s", "peak_gib", "build_pairs_per_s", "part", "ms"] + list(stamp)
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        if new:
            writer.writeheader()
        for row in rows:
            writer.writerow({**row, **stamp})


if __name__ == "__main__":
    main()
