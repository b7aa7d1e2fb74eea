"""Training: gradient accumulation, exact resumption (injected failure and SIGKILL), run-directory safety,
config resolution, out-of-memory messages. Everything runs the `tiny` preset shrunk further through overrides on
a synthetic cache of a few 64x64 sequences."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import distancenet
from distancenet.config import apply_overrides, parse_set_arguments, resolve_config
from distancenet.data import prepare_cache
from distancenet.data.synth import render_dataset
from distancenet.train import InjectedFailure, TrainingError, fit_micro_batch, micro_batch_candidates, train

ROOT = Path(__file__).resolve().parents[1]
# The tiny preset at 64x64 with 8 channels everywhere: a forward and backward of 4 windows takes ~0.1 s.
TINY_MODEL = {"input_size": [64, 64], "widths": {name: 8 for name in distancenet.PRESETS["tiny"]["widths"]},
              "lstm_hidden": 8}


def make_tiny_cache(root: Path) -> Path:
    """4 synthetic sequences of 25 frames (16 windows each): synth's split trains on 1, validates on 1, tests on 2."""
    render_dataset(root / "synth", sequences=4, frames=25, size=(64, 64), seed=0, progress=False)
    return prepare_cache(root / "synth", root / "cache", size=(64, 64), progress=False)


def tiny_config(cache, **overrides) -> dict:
    settings = {"data": str(cache), "model": dict(TINY_MODEL), "epochs": 2, "micro_batch": 4, "effective_batch": 8,
                "progress": False, "deterministic": True, "workers": 0, "device": "cpu"}
    settings.update(overrides)
    return resolve_config("tiny", overrides=settings)


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    return make_tiny_cache(tmp_path_factory.mktemp("tiny-data"))


def final_weights(run_dir: Path) -> dict:
    return torch.load(run_dir / "last.pt", map_location="cpu", weights_only=False)["model"]


def assert_same_weights(a: dict, b: dict, exact=True):
    assert a.keys() == b.keys()
    for name in a:
        if exact:
            assert torch.equal(a[name], b[name]), f"{name} differs"
        else:
            torch.testing.assert_close(a[name], b[name], rtol=1e-4, atol=1e-6, msg=f"{name} differs")


@pytest.fixture(scope="module")
def uninterrupted(tiny_cache, tmp_path_factory):
    """One complete run that the resumed runs must reproduce: 2 epochs x 2 optimizer steps, flips and dropout on."""
    run_dir = tmp_path_factory.mktemp("uninterrupted") / "run"
    summary = train(tiny_config(tiny_cache), run_dir)
    assert summary["step"] == 4
    return run_dir


def test_run_directory_holds_everything(uninterrupted):
    for name in ("run.json", "config.json", "metrics.csv", "last.pt", "best.pt"):
        assert (uninterrupted / name).is_file(), name
    marker = json.loads((uninterrupted / "run.json").read_text())
    assert marker["status"] == "finished" and marker["step"] == 4
    rows = (uninterrupted / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,step,train_loss,val_rmse") and len(rows) == 3
    state = torch.load(uninterrupted / "last.pt", map_location="cpu", weights_only=False)
    assert {"model", "optimizer", "scaler", "epoch", "step", "position", "rng", "config", "preset"} <= state.keys()
    assert state["preset"] == "tiny" and state["epoch"] == 2
    assert not list(uninterrupted.glob(".*tmp*")), "a temporary file was left behind"


def test_resume_after_injected_failure_mid_epoch_is_bitwise_equal(tiny_cache, uninterrupted, tmp_path):
    run_dir = tmp_path / "run"
    config = tiny_config(tiny_cache, checkpoint_every=1)
    with pytest.raises(InjectedFailure):
        train(config, run_dir, fail_at_step=3)  # step 3 is the first of epoch 2: a mid-epoch checkpoint follows it
    state = torch.load(run_dir / "last.pt", map_location="cpu", weights_only=False)
    assert (state["epoch"], state["position"], state["step"]) == (1, 2, 3)
    assert json.loads((run_dir / "run.json").read_text())["status"] == "interrupted"
    summary = train({}, run_dir, resume=True)
    assert summary["step"] == 4
    assert_same_weights(final_weights(run_dir), final_weights(uninterrupted))


def test_resume_after_sigkill_is_bitwise_equal(tiny_cache, uninterrupted, tmp_path):
    run_dir = tmp_path / "run"
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps({k: v for k, v in tiny_config(tiny_cache).items() if k != "train_preset"}))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "models"), os.environ.get("PYTHONPATH", "")]))
    process = subprocess.Popen([sys.executable, "-m", "distancenet", "train", "--preset", "tiny", "--config",
                                str(config_file), "--run-dir", str(run_dir), "--checkpoint-every", "1"],
                               env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "last.pt").exists():
            assert process.poll() is None, "training ended before its first checkpoint"
            assert time.monotonic() < deadline, "no checkpoint within 120 s"
            time.sleep(0.02)
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait()
    assert process.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed_at = torch.load(run_dir / "last.pt", map_location="cpu", weights_only=False)["step"]
    assert killed_at < 4
    train({}, run_dir, resume=True)
    assert_same_weights(final_weights(run_dir), final_weights(uninterrupted))


def test_accumulation_matches_one_big_micro_batch(tiny_cache, uninterrupted, tmp_path):
    # 4 x 2 accumulated must give the update of 8 at once; GroupNorm, since BatchNorm (the tiny preset's) keeps
    # statistics across the micro-batch and so legitimately differs.
    model = {**TINY_MODEL, "dropout": 0.0, "norm": "group"}
    config = tiny_config(tiny_cache, micro_batch=8, model=model)
    reference = tiny_config(tiny_cache, model=model)
    train(config, tmp_path / "big")
    train(reference, tmp_path / "accumulated")
    assert_same_weights(final_weights(tmp_path / "big"), final_weights(tmp_path / "accumulated"), exact=False)
    before = torch.load(uninterrupted / "best.pt", map_location="cpu", weights_only=False)["model"]
    assert any(not torch.equal(before[k], v) for k, v in final_weights(tmp_path / "big").items()), \
        "training changed nothing: the comparison above would be vacuous"


def test_frames_held_on_the_device_train_bitwise_like_the_dataloader(tiny_cache, uninterrupted, tmp_path):
    """data_on_device=true (DeviceWindowLoader; the CPU stands in for the GPU) feeds the same batches, so the run
    ends with the same weights as the uninterrupted DataLoader run."""
    train(tiny_config(tiny_cache, data_on_device=True), tmp_path / "run")
    assert_same_weights(final_weights(tmp_path / "run"), final_weights(uninterrupted))
    with pytest.raises(ValueError, match="data_on_device"):
        tiny_config(tiny_cache, data_on_device="yes")


def test_refuses_a_directory_holding_a_run(tiny_cache, uninterrupted, tmp_path):
    config = tiny_config(tiny_cache)
    with pytest.raises(TrainingError, match="already holds a run.*--resume.*--overwrite"):
        train(config, uninterrupted)
    stranger = tmp_path / "not-a-run"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(TrainingError, match="holds no run"):
        train(config, stranger, overwrite=True)
    assert (stranger / "notes.txt").read_text() == "mine"
    with pytest.raises(TrainingError, match="no run there"):
        train(config, tmp_path / "empty", resume=True)


def test_overwrite_replaces_the_run(tiny_cache, tmp_path):
    run_dir = tmp_path / "run"
    train(tiny_config(tiny_cache, epochs=1), run_dir)
    train(tiny_config(tiny_cache, epochs=1, seed=1), run_dir, overwrite=True)
    assert json.loads((run_dir / "config.json").read_text())["seed"] == 1


def test_resume_refuses_a_checkpoint_of_another_preset(tiny_cache, tmp_path):
    run_dir = tmp_path / "run"
    train(tiny_config(tiny_cache, epochs=1), run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    config["preset"] = "bce"
    (run_dir / "config.json").write_text(json.dumps(config))
    with pytest.raises(TrainingError, match="preset 'tiny'.*'bce'"):
        train({}, run_dir, resume=True)


def test_bad_data_and_split_give_clear_errors(tiny_cache, tmp_path):
    with pytest.raises(TrainingError, match="not a usable cache"):
        train(tiny_config(tmp_path), tmp_path / "run1")
    with pytest.raises(TrainingError, match="--split 'nope'"):
        train(tiny_config(tiny_cache, split="nope"), tmp_path / "run2")


def test_out_of_memory_on_the_first_step_names_a_micro_batch(tiny_cache, tmp_path, monkeypatch):
    model = distancenet.build_model("tiny", **TINY_MODEL)

    def full_gpu(frames):
        raise torch.cuda.OutOfMemoryError("CUDA out of memory (simulated)")

    monkeypatch.setattr(model, "forward", full_gpu)
    with pytest.raises(TrainingError, match=r"micro-batch 4 ran out of GPU memory.*--micro-batch 2"):
        train(tiny_config(tiny_cache), tmp_path / "run", model=model)
    marker = json.loads((tmp_path / "run" / "run.json").read_text())
    assert marker["status"] == "interrupted" and not (tmp_path / "run" / "last.pt").exists()


def test_fit_micro_batch_takes_the_largest_that_fits():
    tried = []

    def trial(size):
        tried.append(size)
        if size > 12:
            raise torch.cuda.OutOfMemoryError("simulated")

    candidates = micro_batch_candidates(512 // 2)
    assert candidates[0] == 64 and all(256 % m == 0 for m in candidates)
    assert fit_micro_batch(trial, candidates) == 8
    assert tried == [64, 32, 16, 8]
    with pytest.raises(TrainingError, match="every size tried"):
        fit_micro_batch(trial, [32, 16])


def test_config_resolution(tmp_path):
    config_file = tmp_path / "c.json"
    config_file.write_text(json.dumps({"lr": 0.5, "model": {"lstm_hidden": 16}}))
    config = resolve_config("paper", config_file, parse_set_arguments(["epochs=3", "model.dropout=0.0",
                                                                       "amp=bf16"]))
    assert (config["lr"], config["epochs"], config["amp"]) == (0.5, 3, "bf16")
    assert config["model"] == {"lstm_hidden": 16, "dropout": 0.0}
    assert (config["betas"], config["weight_decay"], config["effective_batch"]) == ([0.9, 0.999], 1e-3, 512)
    with pytest.raises(ValueError, match="unknown preset 'nope'.*paper"):
        resolve_config("nope")
    with pytest.raises(ValueError, match="unknown config key 'learning_rate'"):
        apply_overrides(config, {"learning_rate": 1})
    with pytest.raises(ValueError, match="amp must be one of"):
        resolve_config("paper", overrides={"amp": "fp8"})
    with pytest.raises(ValueError, match="--set expects key=value"):
        parse_set_arguments(["epochs"])


def test_time_limit_stops_after_a_step_and_resumes_exactly(tiny_cache, uninterrupted, tmp_path):
    run_dir = tmp_path / "run"
    summary = train(tiny_config(tiny_cache, time_limit_s=1e-9), run_dir)  # out of time after the first step
    assert summary["stopped_by_time_limit"] and summary["step"] == 1
    marker = json.loads((run_dir / "run.json").read_text())
    assert marker["status"] == "stopped by time_limit_s" and (run_dir / "best.pt").exists()
    config = json.loads((run_dir / "config.json").read_text())
    config["time_limit_s"] = None  # the saved config is what --resume uses
    (run_dir / "config.json").write_text(json.dumps(config))
    assert train({}, run_dir, resume=True)["step"] == 4
    assert_same_weights(final_weights(run_dir), final_weights(uninterrupted))
