"""The paper's metrics for traveled distance over windows of 10 frames (Kreuzig et al. 2019, Sec. 4):

- RMSE: root mean squared error of the estimated distance, in metres;
- Acc: the fraction of windows whose estimated and true distance, each rounded to full metres, are equal;
- AccDev: the fraction whose rounded distances differ by at most one metre.

Windows whose true or estimated distance is not finite (a pose missing from the trajectory) are left out and not
counted in `windows`.
"""

import math
from collections import OrderedDict

import numpy as np

METRIC_KEYS = ("rmse", "acc", "acc_dev")


def distance_metrics(true, est) -> dict:
    """RMSE, Acc and AccDev of estimated against true window distances (metres); dict(rmse, acc, acc_dev, windows).

    With no valid window every metric is NaN and `windows` is 0, so an empty sequence cannot pass for a perfect one.
    """
    true = np.asarray(true, dtype=np.float64).reshape(-1)
    est = np.asarray(est, dtype=np.float64).reshape(-1)
    if true.shape != est.shape:
        raise ValueError(f"distance_metrics: true and est must have the same length, got {true.size} and {est.size}")
    valid = np.isfinite(true) & np.isfinite(est)
    true, est = true[valid], est[valid]
    if true.size == 0:
        return {"rmse": math.nan, "acc": math.nan, "acc_dev": math.nan, "windows": 0}
    # np.round rounds halves to even; the paper rounds to "full metres", so round halves away from zero instead
    # (distances are non-negative, so floor(x + 0.5)).
    true_m = np.floor(true + 0.5)
    est_m = np.floor(est + 0.5)
    return {
        "rmse": float(np.sqrt(np.mean((est - true) ** 2))),
        "acc": float(np.mean(est_m == true_m)),
        "acc_dev": float(np.mean(np.abs(est_m - true_m) <= 1)),
        "windows": int(true.size),
    }


def sequence_metrics(sequences, true, est) -> "OrderedDict[str, dict]":
    """`distance_metrics` per sequence (in order of first appearance), plus two summaries:

    `mean`: the average of the per-sequence metrics over the sequences (the paper's "averaged over the test
    sequences"; `windows` is the total), and `all`: the metrics of every window pooled.
    """
    sequences = np.asarray(sequences).reshape(-1)
    true = np.asarray(true, dtype=np.float64).reshape(-1)
    est = np.asarray(est, dtype=np.float64).reshape(-1)
    if not (sequences.size == true.size == est.size):
        raise ValueError(f"sequence_metrics: sequences, true and est must have the same length, got "
                         f"{sequences.size}, {true.size} and {est.size}")
    result = OrderedDict()
    for name in dict.fromkeys(sequences.tolist()):
        mask = sequences == name
        result[str(name)] = distance_metrics(true[mask], est[mask])
    per_sequence = [m for m in result.values() if m["windows"] > 0]
    mean = {key: float(np.mean([m[key] for m in per_sequence])) if per_sequence else math.nan for key in METRIC_KEYS}
    mean["windows"] = int(sum(m["windows"] for m in per_sequence))
    result["mean"] = mean
    result["all"] = distance_metrics(true, est)
    return result


def fit_scale(true, est) -> float:
    """The one factor s minimising sum((s * est - true)^2) over the valid windows: the least-squares scale that puts
    a monocular (scale-free) trajectory into metres. Distances scale linearly with the trajectory, so scaling the
    window distances equals scaling the trajectory's translations."""
    true = np.asarray(true, dtype=np.float64).reshape(-1)
    est = np.asarray(est, dtype=np.float64).reshape(-1)
    valid = np.isfinite(true) & np.isfinite(est)
    denominator = float(np.sum(est[valid] ** 2))
    if denominator == 0.0:
        raise ValueError("fit_scale: the estimated trajectory does not move, no scale can be fitted")
    return float(np.sum(est[valid] * true[valid]) / denominator)


def format_table(metrics: dict, title: str = "") -> str:
    """A plain-text table: one row per sequence (and the summaries) with RMSE [m], Acc, AccDev and windows."""
    lines = [title] if title else []
    lines.append(f"{'sequence':>10} {'RMSE [m]':>9} {'Acc':>7} {'AccDev':>7} {'windows':>8}")
    for name, m in metrics.items():
        lines.append(f"{name:>10} {m['rmse']:9.3f} {m['acc']:7.3f} {m['acc_dev']:7.3f} {m['windows']:8d}")
    return "\n".join(lines)
