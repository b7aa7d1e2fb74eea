"""Window dataset and loader: item content, the flip augmentation's determinism, samplers and workers."""

import numpy as np
import pytest
import torch
from torch.utils.data.distributed import DistributedSampler

from distancenet.data import (ContiguousBatchSampler, DataError, DeviceWindowLoader, WindowDataset, make_loader, open_cache,
                              window_distances, write_cache)
from distancenet.data.dataset import collate_windows

H, W = 8, 24


@pytest.fixture
def cache(tmp_path):
    """Sequences "00" (40 frames, 1 m a frame, frame 25's pose missing), "05" (30 frames, 0.5 m a frame, speeding
    up) and "11" (20 frames, no poses)."""
    rng = np.random.default_rng(0)
    frames = {name: rng.integers(0, 256, (n, 3, H, W), dtype=np.uint8) for name, n in (("00", 40), ("05", 30),
                                                                                      ("11", 20))}
    poses = {}
    for name, steps in (("00", np.ones(39)), ("05", 0.5 + 0.01 * np.arange(29))):
        pose = np.tile(np.eye(3, 4), (len(steps) + 1, 1, 1))
        pose[:, 2, 3] = np.concatenate([[0.0], np.cumsum(steps)])
        poses[name] = pose
    poses["00"][25] = np.nan
    return open_cache(write_cache(tmp_path / "cache", frames, poses))


def test_items(cache):
    dataset = WindowDataset(cache, ["00", "05"])
    # 00: 31 windows less the 10 that contain frame 25; 05: 21 windows.
    assert len(dataset) == 21 + 21 and dataset.distances.shape == (42,)
    item = dataset[30]
    assert item["sequence"] == "05" and item["start"] == 9
    assert item["frames"].dtype == torch.uint8 and item["frames"].shape == (10, 3, H, W)
    np.testing.assert_array_equal(item["frames"].numpy(), cache.frames("05")[9:19])
    assert item["distance"].dtype == torch.float32 and item["distance"].shape == ()
    assert float(item["distance"]) == pytest.approx(window_distances(cache.poses("05"))[9])
    starts_00 = [dataset[i]["start"] for i in range(21)]
    assert starts_00 == list(range(16)) + list(range(26, 31))
    assert np.allclose(dataset.distances[:21], 9.0)


def test_unflipped_window_is_a_view_of_the_cache(cache):
    item = WindowDataset(cache, ["05"])[3]
    assert np.shares_memory(item["frames"].numpy(), cache.frames("05"))


def test_stride_window_and_sequences_without_poses(cache):
    dataset = WindowDataset(cache, ["05", "11"], window=5, stride=4)
    starts = [dataset[i]["start"] for i in range(len(dataset))]
    assert starts == list(range(0, 26, 4)) + list(range(0, 16, 4))
    assert np.isnan(dataset.distances[7:]).all() and np.isfinite(dataset.distances[:7]).all()
    assert dataset[0]["frames"].shape[0] == 5


def test_errors(cache):
    with pytest.raises(DataError, match=r"sequences \['07'\] are not in cache"):
        WindowDataset(cache, ["00", "07"])
    with pytest.raises(DataError, match="sequence 11 has 20 frames, fewer than one window of 21"):
        WindowDataset(cache, ["11"], window=21)
    with pytest.raises(DataError, match="flip_prob must be a probability"):
        WindowDataset(cache, ["00"], flip_prob=1.5)
    with pytest.raises(DataError, match="stride must be an int >= 1"):
        WindowDataset(cache, ["00"], stride=0)
    with pytest.raises(IndexError):
        WindowDataset(cache, ["05"])[21]


def test_flip_is_the_whole_window_mirrored(cache):
    dataset = WindowDataset(cache, ["05"], flip_prob=1.0)
    np.testing.assert_array_equal(dataset[4]["frames"].numpy(), cache.frames("05")[4:14, :, :, ::-1])


def test_flips_depend_on_seed_epoch_and_index_only(cache):
    def flips(seed, epoch):
        dataset = WindowDataset(cache, ["00", "05"], flip_prob=0.5, seed=seed)
        dataset.set_epoch(epoch)
        return [dataset.flipped(i) for i in range(len(dataset))]

    assert flips(0, 3) == flips(0, 3)
    assert flips(0, 3) != flips(0, 4) and flips(0, 3) != flips(1, 3)
    everything = sum((flips(0, epoch) for epoch in range(20)), [])
    assert 0.4 < np.mean(everything) < 0.6
    dataset = WindowDataset(cache, ["05"], flip_prob=0.5)
    dataset.set_epoch(3)
    flipped = [i for i in range(len(dataset)) if dataset.flipped(i)]
    np.testing.assert_array_equal(dataset[flipped[0]]["frames"].numpy(),
                                  cache.frames("05")[flipped[0]:flipped[0] + 10, :, :, ::-1])


def epoch_batches(loader, epoch):
    loader.set_epoch(epoch)
    return [(batch["start"].tolist(), batch["sequence"], batch["frames"][:, 0, 0, 0, :4].tolist())
            for batch in loader]


def test_loader_batches_and_reproducible_order(cache):
    dataset = WindowDataset(cache, ["00", "05"], flip_prob=0.5)
    loader = make_loader(dataset, batch_size=8, shuffle=True, workers=0, seed=7)
    batch = next(iter(loader))
    assert batch["frames"].shape == (8, 10, 3, H, W) and batch["frames"].dtype == torch.uint8
    assert batch["distance"].shape == (8,) and len(batch["sequence"]) == 8
    first = epoch_batches(loader, 2)
    epoch_batches(loader, 5)
    # A fresh loader (a resumed run) asked for epoch 2 gives the same order and the same flips.
    again = epoch_batches(make_loader(WindowDataset(cache, ["00", "05"], flip_prob=0.5), 8, True, 0, seed=7), 2)
    assert first == again
    assert first != epoch_batches(loader, 3)
    seen = sorted((s, start) for starts, sequences, _ in first for s, start in zip(sequences, starts))
    assert len(seen) == len(dataset) == len(set(seen))


def test_persistent_workers_follow_set_epoch(cache):
    dataset = WindowDataset(cache, ["05"], flip_prob=0.5)
    in_process = make_loader(dataset, batch_size=4, shuffle=True, workers=0, seed=1)
    with_workers = make_loader(WindowDataset(cache, ["05"], flip_prob=0.5), 4, True, workers=1, seed=1)
    assert with_workers.persistent_workers
    for epoch in (0, 1):
        # The workers were started in epoch 0; epoch 1's flips reach them through shared memory.
        assert epoch_batches(with_workers, epoch) == epoch_batches(in_process, epoch)


def test_distributed_sampler_passthrough(cache):
    dataset = WindowDataset(cache, ["00", "05"])
    shards = []
    for rank in (0, 1):
        sampler = DistributedSampler(dataset, num_replicas=2, rank=rank, shuffle=True, seed=3)
        loader = make_loader(dataset, batch_size=5, shuffle=True, workers=0, seed=0, sampler=sampler)
        loader.set_epoch(1)
        assert sampler.epoch == 1
        shards.append({(s, start) for batch in loader for s, start in zip(batch["sequence"], batch["start"].tolist())})
    assert len(shards[0]) == len(shards[1]) == len(dataset) // 2 and not shards[0] & shards[1]


def test_contiguous_batches(cache):
    dataset = WindowDataset(cache, ["05"])
    loader = make_loader(dataset, batch_size=4, shuffle=True, workers=0, seed=0, contiguous=True)
    batches = [batch["start"].tolist() for batch in loader]
    assert all(b == list(range(b[0], b[0] + len(b))) for b in batches)
    assert sorted(sum(batches, [])) == list(range(21)) and batches != sorted(batches)
    sampler = ContiguousBatchSampler(21, 4, shuffle=False, drop_last=True)
    assert len(sampler) == 5 and list(sampler)[-1] == [16, 17, 18, 19]
    with pytest.raises(ValueError, match="either sampler or contiguous"):
        make_loader(dataset, 4, True, 0, 0, sampler=DistributedSampler(dataset, 2, 0), contiguous=True)
    with pytest.raises(ValueError, match="batch_size must be a positive int"):
        make_loader(dataset, 0, True, 0, 0)


def test_batched_fetch_equals_item_by_item(cache):
    dataset = WindowDataset(cache, ["00", "05"], flip_prob=0.5, seed=4)
    dataset.set_epoch(2)
    indices = [40, 3, 17, 3, 29, 0]
    assert any(dataset.flipped(i) for i in indices) and not all(dataset.flipped(i) for i in indices)
    batch = collate_windows(dataset.__getitems__(indices))
    expected = [dataset[i] for i in indices]
    torch.testing.assert_close(batch["frames"], torch.stack([item["frames"] for item in expected]), rtol=0, atol=0)
    torch.testing.assert_close(batch["distance"], torch.stack([item["distance"] for item in expected]))
    assert batch["sequence"] == [item["sequence"] for item in expected]
    assert batch["start"].tolist() == [item["start"] for item in expected]
    # Items that are not views of one buffer are stacked, not misread.
    stacked = collate_windows(expected)
    torch.testing.assert_close(stacked["frames"], batch["frames"], rtol=0, atol=0)


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
@pytest.mark.parametrize("drop_last", [False, True])
def test_device_loader_equals_the_dataloader(cache, drop_last, device):
    """Frames gathered from the device copy (the CPU stands in for the GPU where there is none): the same windows,
    flips, distances, sequences and starts as make_loader's batches for the same sampler and epoch."""
    dataset = WindowDataset(cache, ["00", "05"], flip_prob=0.5, seed=3)
    sampler = ContiguousBatchSampler(len(dataset), 1, True, seed=1)  # any sampler of window indices
    order = [i for batch in sampler for i in batch]
    reference = make_loader(dataset, 5, False, 0, seed=0, sampler=order, drop_last=drop_last)
    device_loader = DeviceWindowLoader(dataset, 5, sampler=order, device=device, drop_last=drop_last)
    assert device_loader.frames.shape == (40 + 30, 3, H, W) and device_loader.frames.device.type == device
    assert DeviceWindowLoader.frame_bytes(dataset) == 70 * 3 * H * W
    assert DeviceWindowLoader.fits(dataset, device) == (device == "cuda")  # a few KB fit any GPU; never the CPU
    for epoch in (0, 4):
        reference.set_epoch(epoch)
        want = list(reference)
        device_loader.set_epoch(epoch)
        got = list(device_loader)
        assert len(got) == len(want) == len(device_loader)
        for a, b in zip(got, want):
            assert a["frames"].device.type == device
            assert torch.equal(a["frames"].cpu(), b["frames"]) and torch.equal(a["distance"], b["distance"])
            assert a["sequence"] == b["sequence"] and torch.equal(a["start"], b["start"])
            assert a["distance"].dtype == b["distance"].dtype and a["start"].dtype == b["start"].dtype
    flipped = [i for i in order if dataset.flipped(i)]
    assert 0 < len(flipped) < len(order)  # both branches ran
