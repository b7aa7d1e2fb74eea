"""`distancenet evaluate` (a trained model on test sequences) and `distancenet evaluate-poses` (any trajectory in
KITTI format): the paper's RMSE, Acc and AccDev per sequence and averaged, as a table and JSON, with predictions
as CSV and the error-over-time plot of the paper's Figure 3."""

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import torch

from .amp import amp_dtype, autocast
from .metrics import distance_metrics, fit_scale, format_table, sequence_metrics


@torch.no_grad()
def predict(model, dataset, batch_size=32, device=None, amp="none", indices=None, features=None) -> dict:
    """Distances the model estimates for `dataset`'s windows (all, or those at `indices`).

    features: a FrozenFeatureCache of `dataset` (built with this model's frozen weights) to run the model on
    instead of the frames. Returns arrays `sequence`, `start`, `true`, `est` and, for ordinal models,
    `non_monotone`: the fraction of windows whose thresholded outputs are not a run of ones followed by zeros (None
    for the regression preset).
    """
    from torch.utils.data import DataLoader, Subset

    device = torch.device(device) if device is not None else next(model.parameters()).device
    was_training = model.training
    model.eval()
    if features is not None:
        from .feature_cache import FeatureLoader
        if features.dataset is not dataset:
            raise ValueError("predict: features must be a FrozenFeatureCache of this dataset")
        batches = FeatureLoader(features, batch_size, sampler=list(indices) if indices is not None else None)
    else:
        subset = Subset(dataset, list(indices)) if indices is not None else dataset
        # Its own generator: a DataLoader otherwise draws its workers' seed from the global RNG, and a validation
        # pass would change the dropout masks of the training steps after it (and break exact resumption).
        batches = DataLoader(subset, batch_size=batch_size, shuffle=False, generator=torch.Generator())
    sequences, starts, true, est = [], [], [], []
    non_monotone_sum, ordinal = 0.0, None
    for batch in batches:
        with autocast(device, amp_dtype(amp)):
            logits = model(**model.batch_inputs(batch))
        logits = logits.float()
        est.append(model.decode(logits).float().cpu().numpy().reshape(-1))
        true.append(torch.as_tensor(batch["distance"]).float().cpu().numpy().reshape(-1))
        sequences.extend(str(s) for s in batch["sequence"])
        starts.append(torch.as_tensor(batch["start"]).cpu().numpy().reshape(-1))
        ordinal = logits.shape[-1] > 1
        if ordinal:
            from .ordinal import non_monotone_fraction
            non_monotone_sum += float(non_monotone_fraction(torch.sigmoid(logits))) * logits.shape[0]
    model.train(was_training)
    count = len(sequences)
    return {
        "sequence": np.asarray(sequences, dtype=object),
        "start": np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64),
        "true": np.concatenate(true) if true else np.zeros(0),
        "est": np.concatenate(est) if est else np.zeros(0),
        "non_monotone": non_monotone_sum / count if ordinal and count else None,
    }


def write_predictions(path: Path, result: dict) -> None:
    from .train import write_atomically
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(["sequence", "start", "true", "estimated"])
    for row in zip(result["sequence"], result["start"], result["true"], result["est"]):
        writer.writerow([row[0], int(row[1]), f"{row[2]:.6f}", f"{row[3]:.6f}"])
    write_atomically(path, text.getvalue())


def load_trained_model(checkpoint, device="cpu", preset=None):
    """The DistanceNet a `best.pt`/`last.pt` holds, rebuilt from the config saved with it."""
    from . import build_model
    path = Path(checkpoint)
    if not path.is_file():
        raise ValueError(f"checkpoint {str(path)!r} does not exist (expected RUN/best.pt or RUN/last.pt)")
    state = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or "model" not in state or "preset" not in state:
        raise ValueError(f"checkpoint {str(path)!r} is not a DistanceNet training checkpoint")
    if preset is not None and state["preset"] != preset:
        raise ValueError(f"checkpoint {str(path)!r} holds preset {state['preset']!r}, not {preset!r}")
    model_config = dict(state.get("model_config") or {})
    model_config.setdefault("preset", state["preset"])
    model = build_model(**model_config)
    model.load_state_dict(state["model"])
    return model.to(device), state


def evaluate(checkpoint, data, split="paper-a", part="test", out=None, device="auto", batch_size=32,
             plot_frames=500, preset=None) -> dict:
    """Metrics of a trained model on the test sequences of `split`; writes metrics.json, predictions.csv and one
    Figure-3 plot per sequence into `out` (when given)."""
    from . import data as data_module
    from .distributed import pick_device
    from .plots import plot_error_over_time
    from .train import write_atomically

    torch_device = pick_device(device)
    model, state = load_trained_model(checkpoint, torch_device, preset=preset)
    cache = data_module.open_cache(data)
    parts = data_module.resolve_split(split, cache.sequences)
    if part not in parts:
        raise ValueError(f"split {split!r} has no part {part!r}: expected one of {', '.join(parts)}")
    dataset = data_module.WindowDataset(cache, parts[part], window=model.num_frames, stride=1)
    result = predict(model, dataset, batch_size=batch_size, device=torch_device)
    metrics = sequence_metrics(result["sequence"], result["true"], result["est"])
    report = {"checkpoint": str(checkpoint), "preset": state["preset"], "split": split, "part": part,
              "sequences": metrics, "non_monotone": result["non_monotone"]}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_predictions(out / "predictions.csv", result)
        write_atomically(out / "metrics.json", json.dumps(nan_to_none(report), indent=1) + "\n")
        for name in dict.fromkeys(result["sequence"].tolist()):
            mask = result["sequence"] == name
            plot_error_over_time(result["start"][mask], result["true"][mask], result["est"][mask],
                                 out / f"error_over_time_{name}.png", title=f"sequence {name}",
                                 max_frames=plot_frames)
    return report


def evaluate_poses(gt_path, est_path, window=10, align_scale=False) -> dict:
    """The paper's metrics for an estimated trajectory against the ground truth, both in KITTI format.

    Windows are compared where both trajectories have every frame (13-number files may skip frames). With
    `align_scale`, the estimated distances are first multiplied by the one least-squares factor
    (`metrics.fit_scale`): for monocular methods whose scale is arbitrary; the factor is reported as `scale`.
    """
    from .data import read_poses, window_distances

    true = window_distances(read_poses(gt_path), window=window)
    est = window_distances(read_poses(est_path), window=window)
    # A trajectory may stop early (or run past the ground truth): compare the windows both cover.
    count = min(true.size, est.size)
    true, est = true[:count], est[:count]
    scale = fit_scale(true, est) if align_scale else 1.0
    result = distance_metrics(true, est * scale)
    result["scale"] = scale
    return result


def format_report(report: dict) -> str:
    text = format_table(report["sequences"], title=f"{report['preset']} on {report['split']}/{report['part']}")
    if report.get("non_monotone") is not None:
        text += f"\nnon-monotone ordinal outputs: {100 * report['non_monotone']:.2f} % of windows"
    return text


def nan_to_none(value):
    """JSON has no NaN: metrics of an empty set are written as null."""
    if isinstance(value, dict):
        return {k: nan_to_none(v) for k, v in value.items()}
    if isinstance(value, float) and math.isnan(value):
        return None
    return value
