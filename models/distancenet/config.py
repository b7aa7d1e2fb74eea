"""Training configurations: the paper's recipe as the `paper` preset, its ablations, and the small `tiny` preset.

A training config is a flat dict; `model` holds overrides for `distancenet.build_model(preset, **model)`. It is
resolved as: preset < JSON config file (`--config`) < `--set key=value` (dotted keys reach into `model`, e.g.
`--set model.hidden_size=32`) < the common command-line flags; the result is saved as `RUN/config.json`.
"""

import copy
import json
from pathlib import Path

# Kreuzig et al. 2019, Sec. 3-4: Adam (lr 1e-4, betas 0.9/0.999, weight decay 1e-3), up to 200 epochs, an
# effective batch of 512 windows, LSTM gradients clipped to 1, horizontal flips with p=0.5, focal loss weighted by
# class balance.
PAPER = {
    "preset": "paper",          # the model preset passed to build_model
    "model": {},                # overrides for build_model
    "flownet_checkpoint": None,  # pretrained FlowNet weights for the encoder (distancenet.load_flownet_checkpoint)
    "data": None,               # a cache made by `distancenet prepare` / `distancenet synth`
    "split": "paper-a",
    "val_split": "test",        # which part of the split validates (picks best.pt): "val" where the split has one
    "window": 10,
    "stride": 1,
    "epochs": 200,
    "optimizer": "adam",
    "lr": 1e-4,
    "betas": [0.9, 0.999],
    "weight_decay": 1e-3,
    "lr_schedule": "constant",  # "constant" (the paper's) or "onecycle": linear warm-up to lr over lr_warmup of
                                # the optimizer steps, then cosine annealing to lr/25/1e4 (per optimizer step)
    "lr_warmup": 0.3,           # onecycle only: the fraction of all optimizer steps spent warming up
    "effective_batch": 512,
    "micro_batch": "auto",      # an int, or "auto": fitted to the GPU's memory on the first step
    "lstm_clip": 1.0,           # max gradient norm of the LSTM parameters (None: no clipping)
    "flip_prob": 0.5,
    "class_balance": True,      # weight the loss by class balance computed from the training windows
    "amp": "none",              # "none", "bf16", or "fp16" (with a GradScaler)
    "channels_last": True,      # on CUDA only, where cuDNN's convolutions are faster in NHWC
    "device": "auto",
    "workers": 2,
    "data_on_device": "auto",   # hold the training frames in GPU memory and gather windows there (no loader
                                # processes, no per-step host copies): "auto" where they take at most half of the
                                # free GPU memory (an 80 GB GPU: yes; a 12 GB one at 768x256: no), or true / false
    "feature_cache": "auto",    # compute the frozen prefix (conv1..conv3_1 in the paper) once per pair of frames
                                # and train from those features (distancenet.feature_cache): "auto" on a GPU whose
                                # memory holds them in half its free space (paper-a at 768x256 in bf16: 23.4 GB
                                # with flips), true (host memory where the GPU's is short) or false
    "seed": 0,
    "deterministic": False,
    "checkpoint_every": 0,      # also checkpoint every N optimizer steps (0: only at the end of each epoch)
    "time_limit_s": None,       # stop (validated and checkpointed, resumable) after the step that passes this
    "eval_batch": 32,
    "find_unused_parameters": False,
    "progress": True,
}

TRAIN_PRESETS = {
    "paper": PAPER,
    "reg": {**PAPER, "preset": "reg", "class_balance": False},  # regression to metres with MSE
    "bce": {**PAPER, "preset": "bce"},                          # ordinal outputs with plain BCE
    "lstm": {**PAPER, "preset": "lstm"},
    "flownets": {**PAPER, "preset": "flownets"},
    # Small and quick: for the demo and tests (the demo's own settings come from configs/demo.json).
    "tiny": {**PAPER, "preset": "tiny", "split": "synth", "val_split": "val", "epochs": 10, "lr": 1e-3,
             "weight_decay": 0.0, "effective_batch": 16, "micro_batch": 16, "workers": 0},
}

AMP_MODES = ("none", "bf16", "fp16")
LR_SCHEDULES = ("constant", "onecycle")


def preset_config(name: str) -> dict:
    if name not in TRAIN_PRESETS:
        raise ValueError(f"unknown preset {name!r}: expected one of {', '.join(TRAIN_PRESETS)}")
    return copy.deepcopy(TRAIN_PRESETS[name])


def parse_value(text: str):
    """`--set` values: JSON where it parses (numbers, true/false/null, lists, objects), else the plain string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(config: dict, overrides: dict) -> dict:
    """A copy of `config` with `overrides` applied; dotted keys ("model.hidden_size") reach into nested dicts.
    Unknown top-level keys are refused so that a typo cannot silently leave a setting at its default."""
    config = copy.deepcopy(config)
    for key, value in overrides.items():
        head, *rest = key.split(".")
        if head not in config:
            raise ValueError(f"unknown config key {head!r} (in {key!r}): expected one of {', '.join(sorted(config))}")
        if head == "model" and not rest and isinstance(value, dict):
            config["model"].update(value)
            continue
        target = config
        for part in [head, *rest][:-1]:
            if not isinstance(target.get(part), dict):
                raise ValueError(f"config key {key!r}: {part!r} is not a group of settings")
            target = target[part]
        target[([head, *rest])[-1]] = value
    return config


def parse_set_arguments(items) -> dict:
    overrides = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        overrides[key.strip()] = parse_value(value)
    return overrides


def resolve_config(preset: str = "paper", config_file=None, overrides=None) -> dict:
    """The full training config: preset, then the JSON file's keys (which may name another `train_preset`),
    then `overrides`; validated."""
    from_file = {}
    if config_file is not None:
        path = Path(config_file)
        try:
            from_file = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"--config: no such file {str(path)!r}") from None
        except json.JSONDecodeError as error:
            raise ValueError(f"--config: {str(path)!r} is not valid JSON ({error})") from None
        if not isinstance(from_file, dict):
            raise ValueError(f"--config: {str(path)!r} must hold a JSON object of settings")
    overrides = dict(overrides or {})
    preset = overrides.pop("train_preset", from_file.pop("train_preset", preset))
    config = apply_overrides(preset_config(preset), from_file)
    config = apply_overrides(config, overrides)
    config["train_preset"] = preset
    validate(config)
    return config


def validate(config: dict) -> None:
    if config["amp"] not in AMP_MODES:
        raise ValueError(f"amp must be one of {', '.join(AMP_MODES)}, got {config['amp']!r}")
    micro = config["micro_batch"]
    if micro != "auto" and not (isinstance(micro, int) and micro > 0):
        raise ValueError(f"micro_batch must be a positive integer or 'auto', got {micro!r}")
    for key in ("effective_batch", "epochs", "window"):
        if not (isinstance(config[key], int) and config[key] > 0):
            raise ValueError(f"{key} must be a positive integer, got {config[key]!r}")
    if config.get("data_on_device", "auto") not in ("auto", True, False):
        raise ValueError(f"data_on_device must be \"auto\", true or false, got {config['data_on_device']!r}")
    if config.get("feature_cache", "auto") not in ("auto", True, False):
        raise ValueError(f"feature_cache must be \"auto\", true or false, got {config['feature_cache']!r}")
    if not 0.0 <= float(config["flip_prob"]) <= 1.0:
        raise ValueError(f"flip_prob must lie in [0, 1], got {config['flip_prob']!r}")
    # .get: runs saved before these keys existed trained with a constant learning rate
    if config.get("lr_schedule", "constant") not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {config['lr_schedule']!r}")
    warmup = config.get("lr_warmup", PAPER["lr_warmup"])
    if isinstance(warmup, bool) or not isinstance(warmup, (int, float)) or not 0.0 < warmup < 1.0:
        raise ValueError(f"lr_warmup must be a fraction of the optimizer steps in (0, 1), got {warmup!r}")
    if config["optimizer"] != "adam":
        raise ValueError(f"optimizer: only 'adam' (the paper's) is implemented, got {config['optimizer']!r}")
    if not isinstance(config["model"], dict):
        raise ValueError(f"model must be a JSON object of build_model overrides, got {config['model']!r}")
