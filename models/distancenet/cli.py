"""The `distancenet` command: synth, prepare, train, evaluate, evaluate-poses, demo, info.

Errors the user can fix (bad data, a run directory in the way, unknown presets) are printed as one line and exit
with status 2; set DISTANCENET_DEBUG=1 for the traceback.
"""

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

DEMO_CONFIG = Path(__file__).resolve().parent / "configs" / "demo.json"

# Used where configs/demo.json is absent or leaves a key out; the tuned values live there. "synth" holds
# render_dataset's arguments, "train" any training-config keys (distancenet.config; "train_preset" picks the
# preset, "model" overrides build_model), "split" and "part" what the demo evaluates on. These defaults are sized
# for a 2-core CPU (about 400 training windows per epoch at ~2-3 windows/s), not tuned for accuracy.
DEMO_DEFAULTS = {
    "synth": {"sequences": 6, "frames": 150, "size": [192, 64], "seed": 0},
    # time_limit_s keeps the demo within its 10 minutes on a slow machine: training stops (validated,
    # checkpointed) after the step that passes it, leaving time to evaluate.
    "train": {"train_preset": "tiny", "epochs": 3, "time_limit_s": 360},
    "split": "synth",
    "part": "test",
}


def _size(text):
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 768x256, got {text!r}") from None
    return width, height


def _micro_batch(text):
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"--micro-batch must be a positive integer or 'auto', got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    from .config import AMP_MODES, TRAIN_PRESETS
    from .data import synth

    parser = argparse.ArgumentParser(prog="distancenet", description="DistanceNet: traveled distance from "
                                     "monocular frames (Kreuzig, Ochs, Mester, CVPR-W 2019)")
    commands = parser.add_subparsers(dest="command", required=True)

    synth.add_arguments(commands.add_parser("synth", help="render the built-in synthetic data set (KITTI layout)"))

    prepare = commands.add_parser("prepare", help="decode and resize a KITTI-layout root once into a cache")
    prepare.add_argument("root", type=Path, help="KITTI odometry root (sequences/XX/image_2, poses/XX.txt)")
    prepare.add_argument("--out", type=Path, required=True, help="cache folder to write")
    prepare.add_argument("--size", type=_size, default=(768, 256), help="model input WxH (default 768x256)")
    prepare.add_argument("--sequences", nargs="+", default=None, help="sequences to cache (default: all)")
    prepare.add_argument("--rebuild", action="store_true", help="replace a stale or corrupt cache")
    prepare.add_argument("--quiet", action="store_true", help="no progress bar")

    train = commands.add_parser("train", help="train DistanceNet (torchrun --nproc_per_node=N for several GPUs)")
    train.add_argument("--preset", default="paper", choices=sorted(TRAIN_PRESETS), help="training preset")
    train.add_argument("--config", type=Path, help="JSON file of training-config keys (applied over the preset)")
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override one config key (JSON value; model.X reaches build_model), repeatable")
    train.add_argument("--data", help="cache made by `distancenet prepare`")
    train.add_argument("--split", help="paper-a, paper-b or synth")
    # Not "--run": torchrun would take it for an abbreviation of its own --run-path.
    train.add_argument("--run-dir", type=Path, help="run directory to create (default runs/<preset>)")
    train.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue the run in RUN_DIR where it stopped")
    train.add_argument("--overwrite", action="store_true", help="replace the run that --run-dir already holds")
    train.add_argument("--epochs", type=int)
    train.add_argument("--lr", type=float)
    train.add_argument("--micro-batch", type=_micro_batch, help="windows per forward pass, or 'auto' (CUDA)")
    train.add_argument("--effective-batch", type=int, help="windows per optimizer step (paper: 512)")
    train.add_argument("--amp", choices=AMP_MODES)
    train.add_argument("--device", help="auto, cpu, cuda, cuda:1")
    train.add_argument("--workers", type=int, help="data-loading processes")
    train.add_argument("--seed", type=int)
    train.add_argument("--checkpoint-every", type=int, metavar="N", help="also checkpoint every N optimizer steps")
    train.add_argument("--deterministic", action="store_true", help="deterministic algorithms (slower)")
    train.add_argument("--flownet", dest="flownet_checkpoint", help="pretrained FlowNet weights for the encoder")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")

    evaluate = commands.add_parser("evaluate", help="RMSE, Acc, AccDev of a trained model on test sequences")
    evaluate.add_argument("checkpoint", type=Path, help="RUN/best.pt or RUN/last.pt")
    evaluate.add_argument("--data", required=True, help="cache made by `distancenet prepare`")
    evaluate.add_argument("--split", default=None, help="split (default: the one the model was trained on)")
    evaluate.add_argument("--part", default="test", help="which part of the split (default test)")
    evaluate.add_argument("--out", type=Path, help="folder for metrics.json, predictions.csv and the plots")
    evaluate.add_argument("--preset", help="refuse a checkpoint of any other preset")
    evaluate.add_argument("--device", default="auto")
    evaluate.add_argument("--batch-size", type=int, default=32)
    evaluate.add_argument("--json", action="store_true", help="print the metrics as JSON instead of a table")

    poses = commands.add_parser("evaluate-poses", help="the paper's metrics for any KITTI-format trajectory")
    poses.add_argument("--gt", type=Path, required=True, help="ground-truth poses (KITTI format)")
    poses.add_argument("--est", type=Path, required=True, help="estimated poses (12 numbers, or 13 with a frame index)")
    poses.add_argument("--window", type=int, default=10, help="frames per window (paper: 10)")
    poses.add_argument("--align-scale", action="store_true",
                       help="multiply the estimated distances by the one least-squares scale factor first (for "
                            "monocular methods, whose scale is arbitrary); the factor is reported as scale")
    poses.add_argument("--json", action="store_true", help="print one JSON object (rmse, acc, acc_dev, windows)")

    demo = commands.add_parser("demo", help="synthetic data, tiny model, training and evaluation in minutes")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"))
    demo.add_argument("--config", type=Path, default=DEMO_CONFIG, help="demo settings (default configs/demo.json)")
    demo.add_argument("--device", default="auto")

    commands.add_parser("info", help="versions, devices, correlation backends, presets")
    return parser


def _train_config(args):
    from .config import parse_set_arguments, resolve_config
    overrides = parse_set_arguments(args.set)
    flags = {"data": args.data, "split": args.split, "epochs": args.epochs, "lr": args.lr,
             "micro_batch": args.micro_batch, "effective_batch": args.effective_batch, "amp": args.amp,
             "device": args.device, "workers": args.workers, "seed": args.seed,
             "checkpoint_every": args.checkpoint_every, "flownet_checkpoint": args.flownet_checkpoint}
    overrides.update({key: value for key, value in flags.items() if value is not None})
    if args.deterministic:
        overrides["deterministic"] = True
    if args.no_progress:
        overrides["progress"] = False
    return resolve_config(args.preset, args.config, overrides)


def cmd_train(args):
    from .train import train
    if args.resume is not None:
        if args.overwrite:
            raise ValueError("--resume and --overwrite contradict each other: pick one")
        ignored = [f"--{key.replace('_', '-')}" for key, value in vars(args).items()
                   if key not in ("command", "resume", "preset") and value not in (None, False, [])]
        if ignored:
            # Exact resumption needs the run's own settings; changing them midway would be a different run.
            print(f"distancenet train: --resume uses the run's saved config.json; ignoring {' '.join(ignored)}",
                  file=sys.stderr)
        run_dir, config = args.resume, {}
    else:
        config = _train_config(args)
        run_dir = args.run_dir or Path("runs") / args.preset
    from . import distributed
    try:
        summary = train(config, run_dir, resume=args.resume is not None, overwrite=args.overwrite)
    finally:
        distributed.shutdown()  # torchrun: leave the process group cleanly on every rank
    if os.environ.get("RANK", "0") != "0":
        return
    print(f"finished {summary['epoch']} epochs ({summary['step']} steps); best validation RMSE "
          f"{summary['best_rmse']:.3f} m; run {run_dir}")


def cmd_evaluate(args):
    import torch

    from .evaluate import evaluate, format_report, nan_to_none
    split = args.split
    if split is None:
        split = torch.load(args.checkpoint, map_location="cpu", weights_only=False)["config"]["split"] \
            if args.checkpoint.is_file() else "paper-a"
    report = evaluate(args.checkpoint, args.data, split=split, part=args.part, out=args.out, device=args.device,
                      batch_size=args.batch_size, preset=args.preset)
    print(json.dumps(nan_to_none(report), indent=1) if args.json else format_report(report))


def cmd_evaluate_poses(args):
    from .evaluate import evaluate_poses, nan_to_none
    result = evaluate_poses(args.gt, args.est, window=args.window, align_scale=args.align_scale)
    if args.json:
        print(json.dumps(nan_to_none(result)))
        return
    scale = f" (scale x{result['scale']:.4f})" if args.align_scale else ""
    print(f"{args.est} vs {args.gt}{scale}: RMSE {result['rmse']:.3f} m, Acc {result['acc']:.3f}, "
          f"AccDev {result['acc_dev']:.3f} over {result['windows']} windows of {args.window} frames")


def load_demo_config(path) -> dict:
    config = json.loads(json.dumps(DEMO_DEFAULTS))
    path = Path(path)
    if path.is_file():
        try:
            loaded = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"demo config {path} is not valid JSON ({error})") from None
        for key, value in loaded.items():
            if isinstance(value, dict) and isinstance(config.get(key), dict):
                config[key].update(value)
            else:
                config[key] = value
    return config


def run_demo(out, config_path=DEMO_CONFIG, device="auto") -> dict:
    """Synthetic data -> cache -> the tiny preset trained -> evaluated next to a constant predictor (the mean
    training distance) -> OUT/metrics.json and the Figure-3 plot. Settings from configs/demo.json."""
    import numpy as np

    from .config import resolve_config
    from .data import WindowDataset, open_cache, prepare_cache, resolve_split, synth
    from .evaluate import evaluate, format_report
    from .metrics import distance_metrics
    from .plots import plot_error_over_time
    from .train import train, write_atomically

    began = time.perf_counter()
    out = Path(out)
    demo = load_demo_config(config_path)
    out.mkdir(parents=True, exist_ok=True)
    root, cache_dir = out / "data" / "synth", out / "data" / "cache"
    settings = demo["synth"]
    stamp = out / "data" / "synth.json"
    # Rendering is a pure function of its settings: skip it when the same settings rendered this root.
    if not (stamp.is_file() and json.loads(stamp.read_text()) == settings and (root / "poses").is_dir()):
        print(f"demo: rendering the synthetic data set {settings} into {root}", flush=True)
        synth.render_dataset(root, sequences=settings["sequences"], frames=settings["frames"],
                             size=tuple(settings["size"]), seed=settings["seed"], progress=False)
        write_atomically(stamp, json.dumps(settings))
    train_keys = dict(demo["train"])
    preset = train_keys.pop("train_preset", "tiny")
    train_keys.update(data=str(cache_dir), split=demo["split"], device=device)
    config = resolve_config(preset, overrides=train_keys)
    # The cache holds frames at the model's input size, whatever size they were rendered at.
    from .presets import resolve_config as resolve_model_config
    height, width = resolve_model_config(config["preset"], **config["model"])["input_size"]
    prepare_cache(root, cache_dir, size=(width, height), progress=False, rebuild=True)
    summary = train(config, out / "run", overwrite=True)

    report = evaluate(out / "run" / "best.pt", cache_dir, split=demo["split"], part=demo["part"], out=out / "eval",
                      device=device)
    model_metrics = report["sequences"]["all"]
    cache = open_cache(cache_dir)
    parts = resolve_split(demo["split"], cache.sequences)
    mean_distance = float(np.mean(WindowDataset(cache, parts["train"], window=config["window"]).distances))
    test = WindowDataset(cache, parts[demo["part"]], window=config["window"])
    baseline = distance_metrics(test.distances, np.full(len(test), mean_distance))

    with open(out / "eval" / "predictions.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    first = [row for row in rows if row["sequence"] == rows[0]["sequence"]]
    plot_error_over_time([int(r["start"]) for r in first], [float(r["true"]) for r in first],
                         [float(r["estimated"]) for r in first], out / "error_over_time.png",
                         title=f"demo: held-out synthetic sequence {rows[0]['sequence']}")
    result = {"rmse": model_metrics["rmse"], "acc": model_metrics["acc"], "acc_dev": model_metrics["acc_dev"],
              "baseline_rmse": baseline["rmse"], "baseline_acc": baseline["acc"],
              "baseline_acc_dev": baseline["acc_dev"], "windows": model_metrics["windows"],
              "mean_training_distance": mean_distance, "non_monotone": report["non_monotone"],
              "target_met": bool(model_metrics["rmse"] <= 0.5 * baseline["rmse"]),
              "epochs": summary["epoch"], "steps": summary["step"],
              "stopped_by_time_limit": summary["stopped_by_time_limit"], "seconds": time.perf_counter() - began}
    write_atomically(out / "metrics.json", json.dumps(result, indent=1) + "\n")
    print(format_report(report))
    print(f"\n{'':>24} {'RMSE [m]':>9} {'Acc':>7} {'AccDev':>7}")
    print(f"{'DistanceNet (tiny)':>24} {result['rmse']:9.3f} {result['acc']:7.3f} {result['acc_dev']:7.3f}")
    print(f"{'constant (mean ' + format(mean_distance, '.2f') + ' m)':>24} {baseline['rmse']:9.3f} "
          f"{baseline['acc']:7.3f} {baseline['acc_dev']:7.3f}")
    print(f"demo: RMSE {result['rmse']:.3f} m vs constant {baseline['rmse']:.3f} m "
          f"({'meets' if result['target_met'] else 'MISSES'} the target of at most half); "
          f"{result['seconds']:.0f} s; wrote {out / 'metrics.json'} and {out / 'error_over_time.png'}")
    return result


def cmd_info(args):
    import torch

    import distancenet_ops.info

    from . import PRESETS
    from .config import TRAIN_PRESETS
    info = distancenet_ops.info.collect()
    info["model_presets"] = sorted(PRESETS)
    info["train_presets"] = sorted(TRAIN_PRESETS)
    info["cuda_available"] = torch.cuda.is_available()
    print(json.dumps(info, indent=1, default=str))


def main(argv=None):
    args = build_parser().parse_args(argv)
    from .train import TrainingError
    try:
        if args.command == "synth":
            from .data import synth
            synth.run(args)
        elif args.command == "prepare":
            from .data import prepare_cache
            path = prepare_cache(args.root, args.out, size=args.size, sequences=args.sequences,
                                 progress=not args.quiet, rebuild=args.rebuild)
            print(f"prepare: cache at {path}")
        elif args.command == "train":
            cmd_train(args)
        elif args.command == "evaluate":
            cmd_evaluate(args)
        elif args.command == "evaluate-poses":
            cmd_evaluate_poses(args)
        elif args.command == "demo":
            run_demo(args.out, args.config, args.device)
        elif args.command == "info":
            cmd_info(args)
    except (TrainingError, ValueError, FileNotFoundError) as error:
        if os.environ.get("DISTANCENET_DEBUG"):
            raise
        print(f"distancenet {args.command}: error: {error}", file=sys.stderr)
        return 2
    return 0
