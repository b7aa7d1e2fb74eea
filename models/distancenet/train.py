"""`distancenet train`: the paper's training recipe with gradient accumulation, DDP, AMP and exact resumption.

Run directory (only rank 0 writes; every file is written to a temporary name and moved into place):
  run.json     the marker: which run this is and its status; written first, so a directory without it is no run
  config.json  the resolved training config
  metrics.csv  one row per epoch (and TensorBoard events under tensorboard/ where tensorboard is importable)
  last.pt      model, optimizer, scaler, lr scheduler, epoch, step, sampler position, RNG states, config, preset
  best.pt      the weights with the lowest validation RMSE

Exact resumption: the epoch's order of windows comes from DistributedSampler(seed, epoch) and the flips from
WindowDataset.set_epoch (seed, epoch, window), so both are functions of the epoch alone; a checkpoint records
how many micro-batches of the epoch were consumed and the RNG states, and a resumed run skips those windows.
On the CPU with `deterministic` set, the resumed run's final weights equal an uninterrupted run's bit for bit.
"""

import contextlib
import csv
import io
import json
import math
import os
import random
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DistributedSampler, Sampler

from . import distributed
from .amp import amp_dtype, autocast
from .config import validate
from .evaluate import predict
from .metrics import distance_metrics

RUN_MARKER = "run.json"
RUN_FORMAT = 1
CSV_FIELDS = ("epoch", "step", "train_loss", "val_rmse", "val_acc", "val_acc_dev", "lr", "windows_per_s",
              "seconds")


class TrainingError(RuntimeError):
    """A problem the user can fix (bad data, a full GPU, a run directory in the way); the CLI prints it plainly."""


class InjectedFailure(RuntimeError):
    """Raised at `fail_at_step` to simulate a crash (tests of resumption)."""


# ----------------------------------------------------------------------------------------------------------------
# Files

def write_atomically(path: Path, data) -> None:
    """Write text or bytes to a temporary file beside `path` and move it into place, so a crash leaves either the
    old file or the new one, never half of one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as handle:
        handle.write(data.encode() if isinstance(data, str) else data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def save_atomically(obj, path: Path) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    write_atomically(path, buffer.getvalue())


def read_run_marker(run_dir: Path):
    marker = Path(run_dir) / RUN_MARKER
    if not marker.exists():
        return None
    try:
        return json.loads(marker.read_text())
    except json.JSONDecodeError as error:
        raise TrainingError(f"{marker} is damaged ({error}); pass --overwrite to start a new run there") from None


def write_run_marker(run_dir: Path, config: dict, status: str, **extra) -> None:
    marker = {"format": RUN_FORMAT, "train_preset": config.get("train_preset"), "preset": config["preset"],
              "status": status, "updated": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}
    write_atomically(Path(run_dir) / RUN_MARKER, json.dumps(marker, indent=1) + "\n")


def prepare_run_dir(run_dir: Path, config: dict, resume: bool, overwrite: bool) -> dict:
    """Check and claim the run directory; returns the config to train with (the saved one when resuming).

    A directory that holds a run is refused unless resuming it or overwriting it; a non-empty directory that holds
    no run is always refused (it is not ours to delete).
    """
    run_dir = Path(run_dir)
    marker = read_run_marker(run_dir)
    if resume:
        if marker is None:
            raise TrainingError(f"--resume {run_dir}: no run there (no {RUN_MARKER}); start one without --resume")
        saved = json.loads((run_dir / "config.json").read_text())
        validate(saved)
        return saved
    if run_dir.exists() and any(run_dir.iterdir()):
        if marker is None:
            raise TrainingError(f"run directory {run_dir} is not empty and holds no run ({RUN_MARKER} missing); "
                                "choose a new or empty directory")
        if not overwrite:
            raise TrainingError(f"run directory {run_dir} already holds a run (preset {marker.get('preset')!r}, "
                                f"status {marker.get('status')!r}); pass --resume to continue it or --overwrite to "
                                "replace it")
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_marker(run_dir, config, "starting")
    write_atomically(run_dir / "config.json", json.dumps(config, indent=1) + "\n")
    return config


def read_metrics_rows(path: Path, up_to_step: int):
    """The CSV rows a checkpoint at `up_to_step` knows of: rows logged after it belong to the lost future."""
    if not path.exists():
        return []
    with open(path, newline="") as handle:
        return [row for row in csv.DictReader(handle) if int(row["step"]) <= up_to_step]


def write_metrics_rows(path: Path, rows) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=CSV_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    write_atomically(path, text.getvalue())


# ----------------------------------------------------------------------------------------------------------------
# Reproducibility

def seed_everything(seed: int, deterministic: bool) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.benchmark = False
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    else:
        # every step has the same shapes, so cuDNN's one-time search for the fastest convolutions pays off (and is
        # what benchmarks/bench_train.py measures)
        torch.backends.cudnn.benchmark = True


def rng_state() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class _ListSampler(Sampler):
    """Yields a fixed list of indices: the rest of an epoch's order after resuming, or one rank's share."""

    def __init__(self, indices):
        self.indices = list(indices)

    def __iter__(self):
        return iter(self.indices)

    def __len__(self):
        return len(self.indices)


def _make_loader(dataset, batch_size, sampler, workers, seed):
    from .data import make_loader
    return make_loader(dataset, batch_size=batch_size, shuffle=False, workers=workers, seed=seed, sampler=sampler,
                       drop_last=False)


def _device_loader(dataset, sampler, config, device, info):
    """A DeviceWindowLoader (training frames held in GPU memory) where data_on_device asks for one or, for
    "auto", where the frames fit; else None (make_loader's worker processes feed the training)."""
    from .data import DeviceWindowLoader, WindowDataset
    on_device = config.get("data_on_device", "auto")
    if on_device == "auto":
        on_device = isinstance(dataset, WindowDataset) and DeviceWindowLoader.fits(dataset, device)
    if not on_device:
        return None
    if not isinstance(dataset, WindowDataset):  # any device: on the CPU it is a test of the same batches
        raise TrainingError(f"data_on_device: needs a cache-backed WindowDataset, got {type(dataset).__name__}")
    _log(info, f"data on device: {DeviceWindowLoader.frame_bytes(dataset) / 2 ** 30:.1f} GiB of training frames held "
               f"in {device} memory, windows gathered there")
    return DeviceWindowLoader(dataset, 1, sampler=sampler, device=device)  # batch_size set once fitted


def _feature_loader(core, dataset, sampler, config, device, info):
    """A FeatureLoader over a FrozenFeatureCache of the training pairs where feature_cache asks for one or, for
    "auto", where the model's frozen prefix is pairwise and the features fit in GPU memory; else None."""
    from .data import WindowDataset
    from .feature_cache import FeatureLoader, FrozenFeatureCache
    wanted = config.get("feature_cache", "auto")
    if wanted is False:
        return None
    cacheable = core.encoder.cacheable_layer() is not None and isinstance(dataset, WindowDataset)
    if not cacheable:
        if wanted is True:
            raise TrainingError(f"feature_cache: needs a frozen prefix through conv3_1 (frozen: "
                                f"{core.config['frozen']}) and a cache-backed WindowDataset")
        return None
    dtype = amp_dtype(config["amp"])
    size = FrozenFeatureCache.nbytes(core, dataset, dtype or torch.float32)
    fits = device.type == "cuda" and size <= 0.5 * torch.cuda.mem_get_info(device)[0]
    if wanted == "auto" and not fits:
        return None
    storage = device if fits or device.type != "cuda" else torch.device("cpu")
    started = time.perf_counter()
    cache = FrozenFeatureCache(core, dataset, device, storage=storage, autocast_dtype=dtype,
                               progress=info.is_main and config["progress"])
    _log(info, f"feature cache: {core.encoder.cacheable_layer()} of {cache.num_pairs} pairs x {len(cache.flips)} "
               f"flips ({size / 2 ** 30:.1f} GiB in {storage}) computed in {time.perf_counter() - started:.1f} s; "
               "training runs the layers after it")
    return FeatureLoader(cache, 1, sampler=sampler)  # batch_size set once fitted


def _validation_features(core, val_set, train_loader, config, device):
    """With the training features cached, the validation windows' too (no flips), where they are kept alike."""
    from .data import WindowDataset
    from .feature_cache import FeatureLoader, FrozenFeatureCache
    if not isinstance(train_loader, FeatureLoader) or not isinstance(val_set, WindowDataset) or len(val_set) == 0:
        return None
    return FrozenFeatureCache(core, val_set, device, storage=train_loader.cache.storage,
                              autocast_dtype=amp_dtype(config["amp"]))


# ----------------------------------------------------------------------------------------------------------------
# Micro-batch fitting

def micro_batch_candidates(per_rank_batch: int, start: int = 64):
    """Divisors of the per-rank batch from `start` down to 1, so that accumulation steps stay integral."""
    return [m for m in range(min(start, per_rank_batch), 0, -1) if per_rank_batch % m == 0]


def fit_micro_batch(try_step, candidates):
    """The first micro-batch size in `candidates` for which `try_step(size)` does not run out of GPU memory."""
    tried = []
    for size in candidates:
        try:
            try_step(size)
            return size
        except torch.cuda.OutOfMemoryError:
            tried.append(size)
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
    raise TrainingError(f"micro-batch auto: every size tried ({', '.join(map(str, tried))}) ran out of GPU memory; "
                        "use a smaller model (--set model....) or a GPU with more memory")


def _smaller(size: int, per_rank_batch: int) -> int:
    smaller = [m for m in micro_batch_candidates(per_rank_batch, size - 1)]
    return smaller[0] if smaller else 1


# ----------------------------------------------------------------------------------------------------------------
# Training

def lr_scheduler(optimizer, config: dict, total_steps: int):
    """The config's learning-rate schedule, stepped once per optimizer step; None for a constant rate (the paper).

    "onecycle" (Smith & Topin, 2018): linear warm-up from lr/25 to lr over the first `lr_warmup` of the steps,
    then cosine annealing to lr/25/1e4. A short run from scratch tolerates a higher peak rate after a warm-up, and
    the annealed end settles the weights. Adam's betas stay fixed (no momentum cycling).
    """
    schedule = config.get("lr_schedule", "constant")
    if schedule == "constant":
        return None
    # One more than the optimizer steps: OneCycleLR's last rate (the floor) is then where the run ends, instead of
    # one step past its end, where the cosine would rise again (the rate logged after the last step).
    return torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=config["lr"], total_steps=total_steps + 1, pct_start=float(config["lr_warmup"]),
        anneal_strategy="cos", div_factor=25.0, final_div_factor=1e4, cycle_momentum=False)


def _lstm_parameters(model: nn.Module):
    return [p for module in model.modules() if isinstance(module, nn.LSTM)
            for p in module.parameters() if p.requires_grad]


def _log(info, message):
    if info.is_main:
        from tqdm import tqdm
        tqdm.write(message, file=sys.stderr)  # above the progress bar rather than glued to its line


def _class_balance(config, train_set):
    """Per-sample class-balance weights for a batch's distances, with class frequencies counted over every
    training window (paper Sec. 3.3); None when the config turns it off."""
    if not config["class_balance"]:
        return None
    from .losses import class_balance_weights
    reference = torch.as_tensor(np.asarray(train_set.distances, dtype=np.float64))
    return lambda distances: class_balance_weights(distances, reference=reference)


def build_datasets(config: dict):
    """The training and validation WindowDatasets the config names (a cache, a split)."""
    from . import data
    if not config.get("data"):
        raise TrainingError("no data: pass --data CACHE (made by `distancenet prepare ROOT --out CACHE` from KITTI "
                            "or from `distancenet synth --out ROOT`)")
    try:
        cache = data.open_cache(config["data"])
    except (FileNotFoundError, ValueError) as error:
        raise TrainingError(f"--data {config['data']}: not a usable cache ({error}); make one with `distancenet "
                            "prepare ROOT --out CACHE` (ROOT: KITTI odometry, or `distancenet synth --out ROOT`)"
                            ) from None
    try:
        split = data.resolve_split(config["split"], cache.sequences)
    except (KeyError, ValueError) as error:
        raise TrainingError(f"--split {config['split']!r}: {error}") from None
    # The paper's splits have no validation sequences (empty "val"): best.pt is then chosen on the test part.
    val_part = config["val_split"] if split.get(config["val_split"]) else "test"
    # Flips are decided by (seed, epoch, window) in the dataset, so resumed and multi-GPU runs flip alike.
    train_set = data.WindowDataset(cache, split["train"], window=config["window"], stride=config["stride"],
                                   flip_prob=float(config["flip_prob"]), seed=config["seed"])
    val_set = data.WindowDataset(cache, split[val_part], window=config["window"], stride=1)
    return train_set, val_set


def train(config: dict, run_dir, *, resume: bool = False, overwrite: bool = False, model=None, datasets=None,
          fail_at_step=None) -> dict:
    """Train per `config` into `run_dir`; returns the final summary. `model` and `datasets` (train, val) replace
    the ones the config describes (tests); `fail_at_step` raises InjectedFailure after that optimizer step."""
    run_dir = Path(run_dir)
    if resume and (run_dir / "config.json").is_file():
        config = json.loads((run_dir / "config.json").read_text())  # the run's own settings, device included
    info = distributed.init_from_env(config.get("device", "auto"))
    # Rank 0 alone claims the directory; the others learn its verdict, so a refusal stops every rank.
    verdict = None
    if info.is_main:
        try:
            config = prepare_run_dir(run_dir, config, resume, overwrite)
        except TrainingError as error:
            verdict = str(error)
    verdict, config = distributed.broadcast_object((verdict, config), info)
    if verdict is not None:
        raise TrainingError(verdict)

    # Before building anything: a checkpoint of another preset or world size must not be half loaded.
    state = _load_resume_state(run_dir, config, info) if resume else None
    seed_everything(config["seed"], config["deterministic"])
    if model is None:
        from . import build_model
        overrides = dict(config["model"])
        if config["channels_last"] and info.device.type == "cuda":
            overrides.setdefault("channels_last", True)  # cuDNN's convolutions are faster in NHWC
        model = build_model(config["preset"], **overrides)
        if config.get("flownet_checkpoint"):
            from . import load_flownet_checkpoint
            load_flownet_checkpoint(model, config["flownet_checkpoint"])
    train_set, val_set = datasets if datasets is not None else build_datasets(config)
    try:
        summary = _fit(model, train_set, val_set, config, run_dir, info, state, fail_at_step)
    except BaseException as error:
        if info.is_main and (run_dir / RUN_MARKER).exists():
            write_run_marker(run_dir, config, "interrupted", error=f"{type(error).__name__}: {error}")
        raise
    if info.is_main:
        status = "stopped by time_limit_s" if summary["stopped_by_time_limit"] else "finished"
        write_run_marker(run_dir, config, status, **{k: summary[k] for k in ("epoch", "step", "best_rmse")})
    return summary


def _load_resume_state(run_dir: Path, config: dict, info):
    path = run_dir / "last.pt"
    if not path.exists():
        _log(info, f"{run_dir}: no checkpoint yet (interrupted before the first), starting the run from the beginning")
        return None
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("preset") != config["preset"]:
        raise TrainingError(f"{path} was written by preset {state.get('preset')!r}, but this run uses "
                            f"{config['preset']!r}")
    if state["world_size"] != info.world_size:
        raise TrainingError(f"{path} was written by {state['world_size']} processes; resume it with the same number "
                            f"(got {info.world_size}) so that the windows' order stays the same")
    return state


def _fit(model, train_set, val_set, config, run_dir, info, state, fail_at_step):
    device = info.device
    core = model.to(device)
    frozen = set(core.frozen_parameter_names()) if hasattr(core, "frozen_parameter_names") else set()
    for name, parameter in core.named_parameters():
        if name in frozen:
            parameter.requires_grad_(False)
    trainable = [p for p in core.parameters() if p.requires_grad]
    # fused Adam on GPUs: 3.9 ms a step over the paper preset's 358 M parameters on an H100, against 10.6 (for-loop)
    # and 11.5 (foreach; benchmarks/bench_train.py); the state dict is the same, so checkpoints resume either way
    optimizer = torch.optim.Adam(trainable, lr=config["lr"], betas=tuple(config["betas"]),
                                 weight_decay=config["weight_decay"], fused=device.type == "cuda" or None)
    scaler = torch.amp.GradScaler(device.type, enabled=config["amp"] == "fp16")
    lstm_parameters = _lstm_parameters(core)
    class_weights = _class_balance(config, train_set)

    per_rank_batch, remainder = divmod(config["effective_batch"], info.world_size)
    if remainder:
        raise TrainingError(f"effective_batch {config['effective_batch']} is not divisible by the {info.world_size} "
                            "processes")
    micro = state["micro_batch"] if state is not None else config["micro_batch"]
    if micro != "auto" and per_rank_batch % micro:
        raise TrainingError(f"micro_batch {micro} does not divide the per-process batch {per_rank_batch} "
                            f"(effective_batch {config['effective_batch']} / {info.world_size} processes); try one "
                            f"of {micro_batch_candidates(per_rank_batch)}")

    ddp = core
    if info.enabled:
        ddp = nn.parallel.DistributedDataParallel(
            core, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=config["find_unused_parameters"])
    sampler = DistributedSampler(train_set, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                 seed=config["seed"], drop_last=False)

    def micro_step(batch, scale, sync):
        """Forward and backward of one micro-batch: a batch of frames, or of cached prefix features."""
        inputs = core.batch_inputs(batch)
        distances = batch["distance"]
        weights = class_weights(distances).to(device) if class_weights is not None else None
        distances = distances.to(device, non_blocking=True).float()
        no_sync = ddp.no_sync() if info.enabled and not sync else contextlib.nullcontext()
        with no_sync:
            with autocast(device, amp_dtype(config["amp"])):
                logits = ddp(**inputs)
            loss = core.loss(logits.float(), distances, weights=weights)
            scaler.scale(loss * scale).backward()
        return loss.detach()

    # One loader for the whole run (its workers persist); each epoch refills the sampler with that epoch's order,
    # less the micro-batches a resumed checkpoint had already consumed. Made before the micro-batch is fitted, so
    # that frames held in GPU memory count against what fits.
    epoch_indices = _ListSampler([])
    if state is not None:
        core.load_state_dict(state["model"])  # before the feature cache, which computes with the frozen weights
    # Cached frozen features replace the frames altogether (training never sees them then).
    device_loader = _feature_loader(core, train_set, epoch_indices, config, device, info)
    if device_loader is None:
        device_loader = _device_loader(train_set, epoch_indices, config, device, info)
    val_features = _validation_features(core, val_set, device_loader, config, device)
    if micro == "auto":
        micro = _auto_micro_batch(train_set, per_rank_batch, device, micro_step, optimizer, info, device_loader)
    if device_loader is not None:
        device_loader.batch_size = micro
    loader = (device_loader if device_loader is not None
              else _make_loader(train_set, micro, epoch_indices, config["workers"], config["seed"]))
    accumulation = per_rank_batch // micro
    group_size = micro * accumulation
    windows_per_rank = len(sampler)
    steps_per_epoch = math.ceil(windows_per_rank / group_size)

    scheduler = lr_scheduler(optimizer, config, config["epochs"] * steps_per_epoch)
    epoch, position, step, best_rmse, rows = 0, 0, 0, math.inf, []
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        scaler.load_state_dict(state["scaler"])
        if scheduler is not None:
            scheduler.load_state_dict(state["scheduler"])
        epoch, position, step, best_rmse = state["epoch"], state["position"], state["step"], state["best_rmse"]
        set_rng_state(state["rng"][info.rank])
        rows = read_metrics_rows(run_dir / "metrics.csv", step)

    _log(info, f"DistanceNet training: preset {config['preset']!r} (training preset "
               f"{config.get('train_preset')!r}), data {config.get('data')} split {config['split']!r}: "
               f"{len(train_set)} training / {len(val_set)} validation windows; device {device}"
               f"{f' x {info.world_size} processes' if info.enabled else ''}, amp {config['amp']}; micro-batch "
               f"{micro} x {accumulation} accumulation x {info.world_size} = effective batch "
               f"{config['effective_batch']}; {config['epochs']} epochs x {steps_per_epoch} steps = "
               f"{config['epochs'] * steps_per_epoch} optimizer steps"
               f"{f', resuming at epoch {epoch + 1} step {step}' if state is not None else ''}; run {run_dir}")

    writer = None
    if info.is_main:
        try:
            from torch.utils.tensorboard import SummaryWriter
            writer = SummaryWriter(str(run_dir / "tensorboard"), purge_step=step if state is not None else None)
        except ImportError:
            writer = None
    progress = None
    if info.is_main and config["progress"]:
        from tqdm import tqdm
        progress = tqdm(total=config["epochs"] * steps_per_epoch, initial=step, unit="step", dynamic_ncols=True)

    def checkpoint(epoch_done, position_now):
        states = [rng_state()]
        if info.enabled:
            states = [None] * info.world_size
            torch.distributed.all_gather_object(states, rng_state())
        if not info.is_main:
            return
        save_atomically({
            "model": core.state_dict(), "optimizer": optimizer.state_dict(), "scaler": scaler.state_dict(),
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "epoch": epoch_done, "position": position_now, "step": step, "best_rmse": best_rmse,
            "micro_batch": micro, "world_size": info.world_size, "rng": states, "config": config,
            "preset": config["preset"], "model_config": getattr(core, "config", {}),
        }, run_dir / "last.pt")
        write_run_marker(run_dir, config, "running", epoch=epoch_done, step=step)

    first_step = state is None
    deadline = time.monotonic() + config["time_limit_s"] if config["time_limit_s"] else None
    out_of_time = False
    try:
        while epoch < config["epochs"]:
            sampler.set_epoch(epoch)
            if hasattr(train_set, "set_epoch"):
                train_set.set_epoch(epoch)
            order = list(sampler)
            epoch_indices.indices = order[position * micro:]
            core.train()
            started, seen, loss_sum, loss_count = time.perf_counter(), 0, 0.0, 0
            micro_index = position
            out_of_time = False
            for batch in loader:
                begin = micro_index * micro
                group_start = (begin // group_size) * group_size
                group_end = min(group_start + group_size, windows_per_rank)
                n = len(batch["distance"])
                last_in_group = begin + n >= group_end
                try:
                    loss = micro_step(batch, n / (group_end - group_start), sync=last_in_group)
                except torch.cuda.OutOfMemoryError:
                    if not first_step:
                        raise
                    raise TrainingError(f"micro-batch {micro} ran out of GPU memory on the first step; try "
                                        f"--micro-batch {_smaller(micro, per_rank_batch)} (or --micro-batch auto)"
                                        ) from None
                loss_sum += float(loss) * n
                loss_count += n
                seen += n
                micro_index += 1
                if not last_in_group:
                    continue
                first_step = False
                scaler.unscale_(optimizer)
                if config["lstm_clip"] is not None and lstm_parameters:
                    nn.utils.clip_grad_norm_(lstm_parameters, config["lstm_clip"])
                scaler.step(optimizer)
                scaler.update()
                if scheduler is not None:
                    scheduler.step()
                optimizer.zero_grad(set_to_none=True)
                step += 1
                rate = seen * info.world_size / max(time.perf_counter() - started, 1e-9)
                if writer is not None:
                    writer.add_scalar("train/loss", float(loss), step)
                if progress is not None:
                    progress.update(1)
                    progress.set_postfix(epoch=epoch + 1, loss=f"{float(loss):.4f}", win_s=f"{rate:.1f}")
                mid_epoch = group_end < windows_per_rank  # the epoch's last step is checkpointed after validation
                if config["checkpoint_every"] and step % config["checkpoint_every"] == 0 and mid_epoch:
                    checkpoint(epoch, micro_index)
                if fail_at_step is not None and step == fail_at_step:
                    raise InjectedFailure(f"injected failure after optimizer step {step}")
                if deadline is not None:
                    # Every rank must stop after the same step, so rank 0's clock decides.
                    out_of_time = distributed.broadcast_object(time.monotonic() > deadline, info)
                    if out_of_time:
                        break

            val = _validate(core, val_set, config, device, info, val_features)
            if micro_index * micro >= windows_per_rank:
                epoch, position = epoch + 1, 0
            else:  # stopped by the time limit mid-epoch: --resume continues from here
                position = micro_index
            if info.is_main:
                if val["rmse"] < best_rmse:
                    best_rmse = val["rmse"]
                    save_atomically({"model": core.state_dict(), "model_config": getattr(core, "config", {}),
                                     "preset": config["preset"], "config": config, "epoch": epoch, "step": step,
                                     "val": val}, run_dir / "best.pt")
                row = {"epoch": epoch, "step": step, "train_loss": loss_sum / max(loss_count, 1),
                       "val_rmse": val["rmse"], "val_acc": val["acc"], "val_acc_dev": val["acc_dev"],
                       "lr": optimizer.param_groups[0]["lr"],
                       "windows_per_s": seen * info.world_size / max(time.perf_counter() - started, 1e-9),
                       "seconds": time.perf_counter() - started}
                rows.append(row)
                write_metrics_rows(run_dir / "metrics.csv", rows)
                if writer is not None:
                    for key in ("val_rmse", "val_acc", "val_acc_dev", "windows_per_s"):
                        writer.add_scalar(key.replace("val_", "val/"), row[key], step)
                    writer.flush()
                where = f"time_limit_s reached in epoch {epoch + 1}" if position else f"epoch {epoch}"
                _log(info, f"{where}/{config['epochs']} (step {step}): train loss {row['train_loss']:.4f}, validation "
                           f"RMSE {val['rmse']:.3f} m, Acc {val['acc']:.3f}, AccDev {val['acc_dev']:.3f}")
            checkpoint(epoch, position)
            if out_of_time:
                break
    finally:
        if progress is not None:
            progress.close()
        if writer is not None:
            writer.close()
    return {"epoch": epoch, "step": step, "best_rmse": best_rmse, "micro_batch": micro,
            "accumulation": accumulation, "stopped_by_time_limit": out_of_time, "model": core}


def _validate(core, val_set, config, device, info, features=None) -> dict:
    """Validation metrics over the whole set: each rank predicts its share, rank 0's metrics use every window
    (from cached frozen features where `features` holds them)."""
    if len(val_set) == 0:
        return {"rmse": math.nan, "acc": math.nan, "acc_dev": math.nan, "windows": 0}
    indices = list(range(info.rank, len(val_set), info.world_size))
    result = predict(core, val_set, batch_size=config["eval_batch"], device=device, amp=config["amp"],
                     indices=indices, features=features)
    true, est = result["true"], result["est"]
    if info.enabled:
        gathered = [None] * info.world_size
        torch.distributed.all_gather_object(gathered, (true, est))
        true = np.concatenate([g[0] for g in gathered])
        est = np.concatenate([g[1] for g in gathered])
    return distance_metrics(true, est)


def _auto_micro_batch(train_set, per_rank_batch, device, micro_step, optimizer, info, loader=None):
    """On CUDA: the largest micro-batch whose forward and backward fit, tried on real windows (through `loader`'s
    batches where it has them: cached features); elsewhere: 8 or the largest divisor below it (a CPU has no memory
    wall to find, and small batches keep the cores busy)."""
    if device.type != "cuda":
        micro = micro_batch_candidates(per_rank_batch, 8)[0]
        _log(info, f"micro-batch auto: {micro} (not on a GPU)")
        return micro

    def try_step(size):
        indices = list(range(min(size, len(train_set))))
        if loader is not None:
            batch = loader.batch(indices)
        else:
            items = [train_set[i] for i in indices]
            batch = {"frames": torch.stack([item["frames"] for item in items]),
                     "distance": torch.stack([torch.as_tensor(item["distance"]) for item in items])}
        try:
            # no_sync: a trial must not start a collective that another rank, out of memory, never joins
            micro_step(batch, 0.0, sync=False)
            torch.cuda.synchronize(device)
        finally:
            optimizer.zero_grad(set_to_none=True)

    micro = fit_micro_batch(try_step, micro_batch_candidates(per_rank_batch))
    micro = distributed.all_reduce_min(micro, info)  # every rank must accumulate the same number of steps
    _log(info, f"micro-batch auto: {micro} fits in GPU memory")
    return micro
