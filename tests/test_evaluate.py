"""Evaluation: a trained tiny model on held-out synthetic sequences (table, JSON, CSV, Figure-3 PNG) and
`evaluate_poses` on real KITTI trajectories."""

import csv
import json
import math

import numpy as np
import pytest

from distancenet.data import read_poses, window_distances
from distancenet.evaluate import evaluate, evaluate_poses, format_report, load_trained_model
from distancenet.metrics import distance_metrics
from distancenet.plots import plot_error_over_time
from distancenet.train import train

from test_train import make_tiny_cache, tiny_config


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    cache = make_tiny_cache(root)
    train(tiny_config(cache, epochs=1), root / "run")
    return cache, root / "run"


def test_evaluate_writes_metrics_predictions_and_plots(trained, tmp_path):
    cache, run_dir = trained
    report = evaluate(run_dir / "best.pt", cache, split="synth", part="test", out=tmp_path, device="cpu")
    sequences = report["sequences"]
    assert list(sequences) == ["02", "03", "mean", "all"]
    with open(tmp_path / "predictions.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["sequence", "start", "true", "estimated"] and len(rows) == 32
    # The report's metrics are the metrics of the written predictions.
    again = distance_metrics([float(r["true"]) for r in rows], [float(r["estimated"]) for r in rows])
    assert again["rmse"] == pytest.approx(sequences["all"]["rmse"], rel=1e-5)
    assert 0.0 <= report["non_monotone"] <= 1.0
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["sequences"]["02"]["windows"] == 16
    for name in ("02", "03"):
        assert (tmp_path / f"error_over_time_{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "non-monotone" in format_report(report)


def test_checkpoint_of_another_preset_is_refused(trained):
    _, run_dir = trained
    with pytest.raises(ValueError, match="holds preset 'tiny', not 'paper'"):
        load_trained_model(run_dir / "best.pt", preset="paper")
    with pytest.raises(ValueError, match="does not exist"):
        load_trained_model(run_dir / "nothing.pt")


def test_plot_handles_long_sequences(tmp_path):
    start = np.arange(800)
    true = np.full(800, 8.0)
    path = plot_error_over_time(start, true, true + np.sin(start / 30.0), tmp_path / "f.png", max_frames=500)
    assert path.stat().st_size > 1000


def test_evaluate_poses_ground_truth_against_itself_is_perfect(kitti_shared):
    m = evaluate_poses(kitti_shared / "poses" / "10.txt", kitti_shared / "poses" / "10.txt")
    assert (m["rmse"], m["acc"], m["acc_dev"], m["windows"]) == (0.0, 1.0, 1.0, 1201 - 9)


@pytest.mark.parametrize("sequence", ["09", "10"])
def test_evaluate_poses_on_real_estimates(kitti_shared, sequence):
    gt = kitti_shared / "poses" / f"{sequence}.txt"
    stereo = evaluate_poses(gt, kitti_shared / "example_results" / "example_1" / f"{sequence}.txt")
    # example_1 is a metric (stereo-scale) result: well under a metre per 10 frames, most windows right to 1 m.
    assert stereo["windows"] > 1000 and stereo["rmse"] < 1.0 and stereo["acc_dev"] > 0.9
    mono_path = kitti_shared / "example_results" / "example_0" / f"{sequence}.txt"
    raw = evaluate_poses(gt, mono_path)
    aligned = evaluate_poses(gt, mono_path, align_scale=True)
    assert aligned["rmse"] < raw["rmse"] and aligned["scale"] != pytest.approx(1.0)
    # Frames missing from the 13-number file leave their windows out rather than counting as errors.
    est = window_distances(read_poses(mono_path))
    assert raw["windows"] == int(np.isfinite(est[:len(window_distances(read_poses(gt)))]).sum())
    assert math.isfinite(raw["rmse"])


def test_evaluate_poses_with_a_missing_frame(tmp_path):
    # A straight drive at 1 m per frame; the estimate skips frame 12 and is 10% too long per step.
    lines_gt, lines_est = [], []
    for frame in range(30):
        row = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, float(frame)]
        lines_gt.append(" ".join(map(str, row)))
        if frame != 12:
            est_row = row[:11] + [1.1 * frame]
            lines_est.append(" ".join(map(str, [frame] + est_row)))
    (tmp_path / "gt.txt").write_text("\n".join(lines_gt) + "\n")
    (tmp_path / "est.txt").write_text("\n".join(lines_est) + "\n")
    m = evaluate_poses(tmp_path / "gt.txt", tmp_path / "est.txt")
    assert m["windows"] == 21 - 10  # 21 windows, 10 of them contain frame 12
    assert m["rmse"] == pytest.approx(0.9)  # 9 m true, 9.9 m estimated
    assert evaluate_poses(tmp_path / "gt.txt", tmp_path / "est.txt", align_scale=True)["rmse"] == \
        pytest.approx(0.0, abs=1e-9)
