"""The error-over-time plot of the paper's Figure 3: estimated minus true distance per window over the first frames
of a sequence, with the +/-0.5 m band (inside it the rounded distances can agree: Acc) and the +/-1 m band
(AccDev)."""

import io
from pathlib import Path

import numpy as np


def plot_error_over_time(start, true, est, path, title="", max_frames=500) -> Path:
    """Write the plot as PNG (matplotlib's Agg backend: no display needed) atomically to `path`."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from .train import write_atomically

    start = np.asarray(start).reshape(-1)
    error = np.asarray(est, dtype=np.float64).reshape(-1) - np.asarray(true, dtype=np.float64).reshape(-1)
    order = np.argsort(start, kind="stable")
    start, error = start[order], error[order]
    keep = start < start.min() + max_frames if start.size else np.zeros(0, dtype=bool)
    start, error = start[keep], error[keep]

    figure, axes = plt.subplots(figsize=(10, 3.2), dpi=100)
    axes.axhspan(-1.0, 1.0, color="tab:orange", alpha=0.15, label="±1 m")
    axes.axhspan(-0.5, 0.5, color="tab:green", alpha=0.25, label="±0.5 m")
    axes.plot(start, error, color="tab:blue", linewidth=1.0, label="estimated − true")
    axes.axhline(0.0, color="black", linewidth=0.5)
    axes.set_xlabel("frame (start of the 10-frame window)")
    axes.set_ylabel("distance error [m]")
    limit = max(1.5, float(np.nanmax(np.abs(error))) * 1.1) if error.size and np.isfinite(error).any() else 1.5
    axes.set_ylim(-limit, limit)
    axes.set_title(title)
    axes.legend(loc="upper right", fontsize=8)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    path = Path(path)
    write_atomically(path, buffer.getvalue())
    return path
