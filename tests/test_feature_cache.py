"""FrozenFeatureCache: the frozen prefix's features computed once per pair equal what the model computes per window,
and training from them ends where training from frames does (and resumes exactly)."""

import csv

import pytest
import torch

import distancenet
from distancenet.data import WindowDataset, open_cache
from distancenet.feature_cache import FeatureLoader, FrozenFeatureCache
from distancenet.train import InjectedFailure, build_datasets, train

from test_train import TINY_MODEL, assert_same_weights, final_weights, make_tiny_cache, tiny_config

FROZEN_PREFIX = ["conv1", "conv2", "conv3", "conv_redir", "conv3_1"]  # the paper's
FROZEN_PREFIX_FLOWNETS = ["conv1", "conv2", "conv3", "conv3_1"]  # its FlowNetS ablation's (no conv_redir)


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    return make_tiny_cache(tmp_path_factory.mktemp("feature-cache-data"))


def frozen_model(**overrides):
    torch.manual_seed(0)
    frozen = FROZEN_PREFIX if overrides.get("encoder", "flownetc") == "flownetc" else FROZEN_PREFIX_FLOWNETS
    return distancenet.build_model("tiny", **{**TINY_MODEL, "frozen": frozen, **overrides}).eval()


def expected_features(model, dataset, index, flip):
    frames = dataset[index]["frames"]  # the dataset's own flip for this epoch
    if dataset.flipped(index) != flip:
        frames = frames.flip(-1)
    with torch.no_grad():
        return model.encoder.pair_features(model.normalize(frames)[None], last="conv3_1")


@pytest.mark.parametrize("encoder, channels_last", [("flownetc", False), ("flownetc", True), ("flownets", False)])
def test_gathered_features_equal_the_models_own(tiny_cache, encoder, channels_last):
    model = frozen_model(channels_last=channels_last, encoder=encoder)
    dataset = WindowDataset(open_cache(tiny_cache), ["00", "01"], window=10, flip_prob=0.5, seed=3)
    cache = FrozenFeatureCache(model, dataset, "cpu", chunk=5)  # chunks of 5 pairs: windows straddle chunks
    assert cache.flips == (False, True) and cache.num_pairs == 2 * 24
    assert cache.features.nbytes == FrozenFeatureCache.nbytes(model, dataset)
    indices = [0, 7, 15, 16, len(dataset) - 1]  # first, middle and last windows of both sequences
    for flip in (False, True):
        gathered = cache.gather(indices, [flip] * len(indices))
        assert gathered.shape == (len(indices) * 9, *cache.feature_shape)
        for slot, index in enumerate(indices):
            torch.testing.assert_close(gathered[9 * slot:9 * slot + 9], expected_features(model, dataset, index, flip),
                                       rtol=1e-5, atol=1e-6)
    # the dataset's flips of this epoch by default, and the model's output from them equals its output from frames
    dataset.set_epoch(1)
    batch = FeatureLoader(cache, len(indices)).batch(indices)
    frames = torch.stack([dataset[i]["frames"] for i in indices])
    assert any(dataset.flipped(i) for i in indices) and not all(dataset.flipped(i) for i in indices)
    with torch.no_grad():
        torch.testing.assert_close(model(prefix_features=batch["features"]), model(model.normalize(frames)),
                                   rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(batch["distance"], torch.as_tensor(dataset.distances[indices], dtype=torch.float32))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("storage", ["cuda", "cpu"])
def test_gpu_cache_in_gpu_or_host_memory(tiny_cache, storage):
    model = frozen_model(channels_last=True).cuda()
    dataset = WindowDataset(open_cache(tiny_cache), ["00", "01"], window=10, flip_prob=0.5, seed=3)
    cache = FrozenFeatureCache(model, dataset, "cuda", storage=storage, autocast_dtype=torch.bfloat16)
    assert cache.features.device.type == storage and cache.features.dtype == torch.bfloat16
    indices = [0, 15, 16, len(dataset) - 1]
    for flip in (False, True):
        gathered = cache.gather(indices, [flip] * len(indices))
        assert gathered.is_cuda
        with torch.autocast("cuda", dtype=torch.bfloat16):
            expected = torch.cat([expected_features(model, dataset, i, flip) for i in indices])
        torch.testing.assert_close(gathered, expected, rtol=2e-2, atol=2e-2)


def test_bad_uses_are_refused(tiny_cache):
    dataset = WindowDataset(open_cache(tiny_cache), ["00"], window=10)
    with pytest.raises(ValueError, match="frozen prefix"):
        FrozenFeatureCache(distancenet.build_model("tiny", **TINY_MODEL), dataset, "cpu")
    model = frozen_model()
    cache = FrozenFeatureCache(model, dataset, "cpu")
    assert cache.flips == (False,)
    with pytest.raises(ValueError, match="built without flips"):
        cache.gather([0], [True])
    with pytest.raises(ValueError, match="either frames or prefix_features"):
        model()
    with pytest.raises(ValueError, match=r"prefix_features must be \(N\*9"):
        model(prefix_features=cache.gather([0])[:5])
    with pytest.raises(ValueError, match="frozen prefix through conv3_1"):
        distancenet.build_model("tiny", **TINY_MODEL)(prefix_features=cache.gather([0]))


def cached_config(cache, **overrides):
    model = {**TINY_MODEL, "frozen": FROZEN_PREFIX, "norm": "group"}
    return tiny_config(cache, model=model, **overrides)


def test_training_from_cached_features_matches_training_from_frames(tiny_cache, tmp_path, monkeypatch):
    from_frames = train(cached_config(tiny_cache, feature_cache=False), tmp_path / "frames")
    gathered = []
    original = FeatureLoader.batch
    monkeypatch.setattr(FeatureLoader, "batch", lambda self, indices: gathered.append(indices) or original(self, indices))
    from_cache = train(cached_config(tiny_cache, feature_cache=True), tmp_path / "cached")
    assert from_cache["step"] == from_frames["step"] == 4
    frames_weights, cached_weights = final_weights(tmp_path / "frames"), final_weights(tmp_path / "cached")
    assert_same_weights(frames_weights, cached_weights, exact=False)
    # validation ran on cached features too (every validation window once per epoch) and measured the same
    config = cached_config(tiny_cache, feature_cache=True)
    val_windows = len(build_datasets(config)[1])
    assert sum(len(indices) for indices in gathered) == 2 * (16 + val_windows)  # 2 epochs, all 16 training windows
    rows = [list(csv.DictReader(open(tmp_path / run / "metrics.csv"))) for run in ("frames", "cached")]
    assert [float(r["val_rmse"]) for r in rows[1]] == pytest.approx([float(r["val_rmse"]) for r in rows[0]],
                                                                    rel=1e-5)
    start = frozen_model(norm="group").state_dict()
    trained = [k for k in cached_weights if not torch.equal(start[k], cached_weights[k])]
    assert trained and all(not k.startswith(tuple(f"encoder.{n}." for n in FROZEN_PREFIX)) for k in trained)
    with pytest.raises(ValueError, match="feature_cache"):
        cached_config(tiny_cache, feature_cache="yes")


def test_training_from_cached_features_resumes_exactly(tiny_cache, tmp_path):
    config = cached_config(tiny_cache, feature_cache=True)
    train(config, tmp_path / "whole")
    with pytest.raises(InjectedFailure):
        train(config, tmp_path / "resumed", fail_at_step=3)
    train(config, tmp_path / "resumed", resume=True)
    assert_same_weights(final_weights(tmp_path / "resumed"), final_weights(tmp_path / "whole"))


def test_feature_cache_true_needs_a_frozen_prefix(tiny_cache, tmp_path):
    from distancenet.train import TrainingError
    with pytest.raises(TrainingError, match="feature_cache: needs a frozen prefix"):
        train(tiny_config(tiny_cache, feature_cache=True), tmp_path / "run")
