"""The `distancenet` command line: evaluate-poses --json on real KITTI files, clear errors with exit status 2,
and train/evaluate through the CLI on a tiny synthetic cache."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from distancenet.cli import load_demo_config, main

from test_train import TINY_MODEL, make_tiny_cache

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "models"), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "distancenet", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=300)


def test_evaluate_poses_json(kitti_shared):
    result = run_cli("evaluate-poses", "--gt", kitti_shared / "poses" / "09.txt", "--est",
                     kitti_shared / "example_results" / "example_1" / "09.txt", "--json")
    assert result.returncode == 0, result.stderr
    metrics = json.loads(result.stdout)
    assert {"rmse", "acc", "acc_dev", "windows"} <= metrics.keys()
    assert 0 < metrics["rmse"] < 1.0 and metrics["windows"] > 1500


def test_bad_input_gives_one_line_and_status_2(tmp_path, capsys):
    assert main(["evaluate-poses", "--gt", str(tmp_path / "missing.txt"), "--est", str(tmp_path / "x.txt")]) == 2
    assert "distancenet evaluate-poses: error:" in capsys.readouterr().err
    assert main(["train", "--preset", "tiny", "--data", str(tmp_path), "--run-dir", str(tmp_path / "run"),
                 "--no-progress", "--device", "cpu"]) == 2
    assert "not a usable cache" in capsys.readouterr().err
    assert main(["train", "--preset", "tiny", "--set", "no_such_key=1", "--run-dir", str(tmp_path / "r2")]) == 2
    assert "unknown config key 'no_such_key'" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: unknown preset, listing the choices
        main(["train", "--preset", "nope"])
    assert "invalid choice: 'nope'" in capsys.readouterr().err


def test_train_then_evaluate_through_the_cli(tmp_path, capsys):
    cache = make_tiny_cache(tmp_path)
    common = ["--preset", "tiny", "--data", str(cache), "--run-dir", str(tmp_path / "run"), "--epochs", "1",
              "--micro-batch", "4", "--effective-batch", "8", "--workers", "0", "--device", "cpu", "--no-progress",
              "--set", "model=" + json.dumps(TINY_MODEL)]
    assert main(["train", *common]) == 0
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["model"] == TINY_MODEL and config["epochs"] == 1 and config["effective_batch"] == 8
    assert main(["train", *common]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "run" / "best.pt"), "--data", str(cache), "--device", "cpu",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["split"] == "synth" and report["sequences"]["all"]["windows"] == 32
    assert main(["evaluate", str(tmp_path / "run" / "best.pt"), "--data", str(cache), "--preset", "reg"]) == 2
    assert "holds preset 'tiny', not 'reg'" in capsys.readouterr().err


def test_demo_config_overrides_defaults(tmp_path):
    path = tmp_path / "demo.json"
    path.write_text(json.dumps({"synth": {"frames": 50}, "train": {"epochs": 3}}))
    config = load_demo_config(path)
    from distancenet.cli import DEMO_DEFAULTS
    assert config["synth"] == {**DEMO_DEFAULTS["synth"], "frames": 50}
    assert config["train"] == {**DEMO_DEFAULTS["train"], "epochs": 3}
    assert load_demo_config(tmp_path / "absent.json")["split"] == "synth"


def test_demo_end_to_end_on_a_small_config(tmp_path):
    from distancenet.cli import run_demo
    config = tmp_path / "demo.json"
    config.write_text(json.dumps({"synth": {"sequences": 4, "frames": 25, "size": [64, 64]},
                                  "train": {"epochs": 1, "workers": 0, "model": TINY_MODEL}}))
    result = run_demo(tmp_path / "demo", config, device="cpu")
    saved = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert {"rmse", "acc", "acc_dev", "baseline_rmse"} <= saved.keys()
    assert saved["rmse"] == pytest.approx(result["rmse"]) and saved["windows"] == 32
    assert saved["baseline_rmse"] > 0
    assert (tmp_path / "demo" / "error_over_time.png").read_bytes()[:4] == b"\x89PNG"
