"""The learning-rate schedule of train.py (`lr_schedule`): per optimizer step, and exact across resumption."""

import csv

import pytest
import torch

import distancenet
from distancenet.config import resolve_config
from distancenet.data import prepare_cache
from distancenet.data.synth import render_dataset
from distancenet.train import InjectedFailure, train

SMALL = {"input_size": [64, 64], "widths": {name: 8 for name in distancenet.PRESETS["tiny"]["widths"]},
         "lstm_hidden": 8}


def config(cache, **overrides):
    settings = {"data": str(cache), "model": dict(SMALL), "epochs": 2, "micro_batch": 4, "effective_batch": 8,
                "progress": False, "deterministic": True, "workers": 0, "device": "cpu", "lr": 1e-2,
                "lr_schedule": "onecycle", "lr_warmup": 0.3}
    settings.update(overrides)
    return resolve_config("tiny", overrides=settings)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("schedule-data")
    # 4 sequences of 25 frames: 16 training windows, so 2 optimizer steps per epoch at a batch of 8.
    render_dataset(root / "synth", sequences=4, frames=25, size=(64, 64), seed=0, progress=False)
    return prepare_cache(root / "synth", root / "cache", size=(64, 64), progress=False)


@pytest.fixture(scope="module")
def onecycle_run(cache, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("onecycle") / "run"
    assert train(config(cache), run_dir)["step"] == 4
    return run_dir


def logged_lrs(run_dir):
    with open(run_dir / "metrics.csv", newline="") as handle:
        return [float(row["lr"]) for row in csv.DictReader(handle)]


def test_onecycle_warms_up_then_anneals(onecycle_run):
    # 4 steps, 30% warm-up: after step 2 (epoch 1) the rate is past its peak of 1e-2, after step 4 at the floor.
    after_epoch_1, after_epoch_2 = logged_lrs(onecycle_run)
    assert 1e-3 < after_epoch_1 < 1e-2
    assert after_epoch_2 == pytest.approx(1e-2 / 25 / 1e4, rel=1e-6)
    state = torch.load(onecycle_run / "last.pt", map_location="cpu", weights_only=False)
    assert state["scheduler"]["last_epoch"] == 4


def test_constant_keeps_the_rate_and_saves_no_schedule(cache, tmp_path):
    train(config(cache, lr_schedule="constant", epochs=1), tmp_path / "run")
    assert logged_lrs(tmp_path / "run") == [1e-2]
    assert torch.load(tmp_path / "run" / "last.pt", map_location="cpu", weights_only=False)["scheduler"] is None


def test_resume_mid_schedule_is_bitwise_equal(cache, onecycle_run, tmp_path):
    run_dir = tmp_path / "run"
    with pytest.raises(InjectedFailure):
        train(config(cache, checkpoint_every=1), run_dir, fail_at_step=3)
    train({}, run_dir, resume=True)
    resumed = torch.load(run_dir / "last.pt", map_location="cpu", weights_only=False)
    reference = torch.load(onecycle_run / "last.pt", map_location="cpu", weights_only=False)
    assert resumed["scheduler"] == reference["scheduler"]
    for name, tensor in reference["model"].items():
        assert torch.equal(resumed["model"][name], tensor), f"{name} differs"
    assert logged_lrs(run_dir) == logged_lrs(onecycle_run)


@pytest.mark.parametrize("key, value", [("lr_schedule", "cosine"), ("lr_warmup", 0.0), ("lr_warmup", 1.5),
                                        ("lr_warmup", True)])
def test_bad_schedule_settings_name_the_key(cache, key, value):
    with pytest.raises(ValueError, match=key):
        config(cache, **{key: value})
