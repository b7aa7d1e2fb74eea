"""Windows of consecutive frames from a cache, and the DataLoader that feeds them to training.

Workers only slice memory maps and stack uint8: normalisation to float happens on the device
(model.normalize), which keeps host memory traffic at 1 byte per pixel (a 10x3x256x768 window is 5.9 MB).
"""

import math

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, default_collate, get_worker_info

from .cache import Cache, open_cache
from .kitti import DataError


class WindowDataset(Dataset):
    """Every `window` consecutive frames starting at every `stride`-th frame of the given sequences.

    Item: dict(frames=uint8 (T, 3, H, W), distance=float32 () metres traveled, sequence=str, start=int).
    A window that lacks a pose is left out; a sequence without poses (KITTI 11-21) gives every window with
    distance NaN, for inference. The paper's augmentation flips the whole window horizontally (the same flip for
    all frames, so the motion stays consistent) with probability flip_prob, decided by (seed, epoch, index)
    alone: call set_epoch(epoch) before each epoch and a resumed run draws the same flips.
    """

    def __init__(self, cache, sequences, window=10, stride=1, flip_prob=0.0, seed=0):
        self.cache = cache if isinstance(cache, Cache) else open_cache(cache)
        if isinstance(sequences, str):
            sequences = [sequences]
        self.sequences = list(sequences)
        if not self.sequences:
            raise DataError("WindowDataset: sequences is empty; expected names such as ['00', '02']")
        missing = [s for s in self.sequences if s not in self.cache.sequences]
        if missing:
            raise DataError(f"WindowDataset: sequences {missing} are not in cache {self.cache.path}; "
                            f"it has {self.cache.sequences}")
        for name, value, minimum in (("window", window, 2), ("stride", stride, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise DataError(f"WindowDataset: {name} must be an int >= {minimum}, got {value!r}")
        if not (isinstance(flip_prob, (int, float)) and 0.0 <= flip_prob <= 1.0):
            raise DataError(f"WindowDataset: flip_prob must be a probability in [0, 1], got {flip_prob!r}")
        self.window, self.stride, self.flip_prob, self.seed = window, stride, float(flip_prob), int(seed)

        sequence_index, starts, distances = [], [], []
        for i, sequence in enumerate(self.sequences):
            num_frames = self.cache.num_frames(sequence)
            if num_frames < window:
                raise DataError(f"WindowDataset: sequence {sequence} has {num_frames} frames, fewer than one "
                                f"window of {window}")
            start = np.arange(0, num_frames - window + 1, stride)
            distance = self.cache.distances(sequence, window)
            if distance is None:
                distance = np.full(len(start), np.nan)
            else:
                distance = distance[start]
                start, distance = start[np.isfinite(distance)], distance[np.isfinite(distance)]
            sequence_index.append(np.full(len(start), i))
            starts.append(start)
            distances.append(distance)
        self._sequence_index = np.concatenate(sequence_index)
        self._starts = np.concatenate(starts)
        self.distances = np.concatenate(distances)
        if len(self.distances) == 0:
            raise DataError(f"WindowDataset: no window of {window} frames with poses in sequences {self.sequences}")
        # In shared memory so that set_epoch in the main process reaches persistent workers' copies.
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()

    def __len__(self):
        return len(self._starts)

    def set_epoch(self, epoch):
        self._epoch.fill_(int(epoch))

    @property
    def epoch(self):
        return int(self._epoch)

    def flipped(self, index):
        """Whether window `index` is flipped this epoch: a pure function of (seed, epoch, index)."""
        if self.flip_prob == 0.0:
            return False
        return bool(np.random.default_rng((self.seed, self.epoch, int(index))).random() < self.flip_prob)

    def __getitem__(self, index):
        if not 0 <= index < len(self):
            raise IndexError(f"WindowDataset: index {index} out of range for {len(self)} windows")
        sequence = self.sequences[self._sequence_index[index]]
        start = int(self._starts[index])
        # A view of the memory map: no copy here; the batch collation does the one copy into shared memory.
        frames = torch.from_numpy(self.cache.frames(sequence)[start:start + self.window])
        if self.flipped(index):
            frames = frames.flip(-1)
        return {"frames": frames, "distance": torch.tensor(self.distances[index], dtype=torch.float32),
                "sequence": sequence, "start": start}

    def __getitems__(self, indices):
        """A batch's items, as DataLoader fetches them: every window copied once (flipped or not) straight into
        one batch buffer, in shared memory inside a worker so that it reaches the main process without another
        copy; the items' frames are views of it and collate_windows passes the buffer on as the batch.

        Per-item fetching would copy flipped windows twice and allocate (page-fault) a temporary for each, which
        at 5.9 MB a window costs more than the copy itself.
        """
        indices = [int(index) for index in indices]
        for index in indices:
            if not 0 <= index < len(self):
                raise IndexError(f"WindowDataset: index {index} out of range for {len(self)} windows")
        width, height = self.cache.size
        buffer = _batch_buffer((len(indices), self.window, 3, height, width))
        items = []
        for slot, index in enumerate(indices):
            sequence = self.sequences[self._sequence_index[index]]
            start = int(self._starts[index])
            frames = torch.from_numpy(self.cache.frames(sequence)[start:start + self.window])
            if self.flipped(index):
                torch.ops.aten.flip.out(frames, [-1], out=buffer[slot])
            else:
                buffer[slot].copy_(frames)
            items.append({"frames": buffer[slot], "distance": torch.tensor(self.distances[index], dtype=torch.float32),
                          "sequence": sequence, "start": start})
        return items

    def __repr__(self):
        return (f"WindowDataset({len(self)} windows of {self.window} frames, stride {self.stride}, sequences "
                f"{self.sequences}, flip_prob {self.flip_prob})")


def _batch_buffer(shape):
    """An uninitialised uint8 tensor, allocated in shared memory when called in a DataLoader worker (as
    default_collate does for its batches), so that sending it to the main process moves only a handle."""
    if get_worker_info() is None:
        return torch.empty(shape, dtype=torch.uint8)
    storage = torch.UntypedStorage._new_shared(math.prod(shape))
    return torch.empty(0, dtype=torch.uint8).set_(storage).view(shape)


def collate_windows(items):
    """Batch of items: dict(frames (B, T, 3, H, W), distance (B,), sequence [B], start (B,)).

    Items from WindowDataset.__getitems__ are consecutive views of one batch buffer, which becomes the batch
    as is; any other items (e.g. from __getitem__) are stacked.
    """
    frames = [item["frames"] for item in items]
    first = frames[0]
    storage = first.untyped_storage()
    step = first.numel()
    if (first.storage_offset() == 0 and storage.nbytes() == step * len(frames)
            and all(f.untyped_storage().data_ptr() == storage.data_ptr() and f.storage_offset() == i * step
                    and f.is_contiguous() for i, f in enumerate(frames))):
        batch_frames = torch.empty(0, dtype=first.dtype).set_(storage).view(len(frames), *first.shape)
    else:
        # Into shared memory in a worker, as default_collate does: a private batch would be copied to be sent.
        batch_frames = torch.stack(frames, out=_batch_buffer((len(frames), *first.shape)))
    rest = default_collate([{key: value for key, value in item.items() if key != "frames"} for item in items])
    return {"frames": batch_frames, **rest}


class ContiguousBatchSampler(Sampler):
    """Batches of consecutive windows (overlapping frames, contiguous reads), in a shuffled order of batches.

    Reading a batch is then one sequential stretch of the cache file, which matters when the cache is larger
    than the page cache (disk reads); with the cache in RAM random windows are as fast. The windows of a
    batch are correlated (the same road seconds apart), so prefer random batches for training unless I/O bound.
    Not for DistributedDataParallel: pass a DistributedSampler to make_loader instead.
    """

    def __init__(self, num_windows, batch_size, shuffle=True, seed=0, drop_last=False):
        self.num_windows, self.batch_size, self.shuffle = num_windows, batch_size, shuffle
        self.seed, self.drop_last, self.epoch = seed, drop_last, 0

    def set_epoch(self, epoch):
        self.epoch = int(epoch)

    def __len__(self):
        return self.num_windows // self.batch_size if self.drop_last else math.ceil(self.num_windows / self.batch_size)

    def __iter__(self):
        order = np.arange(len(self))
        if self.shuffle:
            order = np.random.default_rng((self.seed, self.epoch)).permutation(order)
        for batch in order:
            yield list(range(batch * self.batch_size, min((batch + 1) * self.batch_size, self.num_windows)))


class EpochShuffleSampler(Sampler):
    """A random order of all windows that is a function of (seed, epoch) alone.

    DataLoader's own shuffling draws from a generator that it also consumes for worker seeds, differently with
    and without workers; an order that depends on nothing else reproduces across worker counts and restarts.
    """

    def __init__(self, num_windows, seed=0):
        self.num_windows, self.seed, self.epoch = num_windows, seed, 0

    def set_epoch(self, epoch):
        self.epoch = int(epoch)

    def __len__(self):
        return self.num_windows

    def __iter__(self):
        return iter(np.random.default_rng((self.seed, self.epoch)).permutation(self.num_windows).tolist())


class WindowLoader(DataLoader):
    """A DataLoader that knows its seed: set_epoch(epoch) makes epoch `epoch` (its order and flips) the same
    whenever it runs, in a fresh process resuming from a checkpoint too."""

    def set_epoch(self, epoch):
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        for sampler in (self.sampler, self.batch_sampler):
            if hasattr(sampler, "set_epoch"):
                sampler.set_epoch(epoch)
        if self.generator is not None:
            # Worker seeds are drawn from it (for any randomness a caller's transform might add).
            self.generator.manual_seed(self.epoch_seed(epoch))

    def epoch_seed(self, epoch):
        return int(np.random.SeedSequence((self.seed, int(epoch))).generate_state(1)[0])


def make_loader(dataset, batch_size, shuffle, workers, seed, sampler=None, drop_last=False, contiguous=False,
                prefetch_factor=2) -> WindowLoader:
    """DataLoader of window batches: dict(frames=uint8 (B, T, 3, H, W), distance=(B,), sequence=[B], start=(B,)).

    workers > 0: persistent worker processes (no re-fork, no re-mapping of the cache each epoch); pinned host
    memory where CUDA is available, so .to(device, non_blocking=True) overlaps. sampler: e.g. a
    DistributedSampler, which then owns shuffling (shuffle is ignored). contiguous: ContiguousBatchSampler.
    Call loader.set_epoch(epoch) before every epoch.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"make_loader: batch_size must be a positive int, got {batch_size!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"make_loader: workers must be an int >= 0, got {workers!r}")
    if sampler is not None and contiguous:
        raise ValueError("make_loader: pass either sampler or contiguous=True, not both")
    generator = torch.Generator()
    options = dict(num_workers=workers, pin_memory=torch.cuda.is_available(), persistent_workers=workers > 0,
                   generator=generator, prefetch_factor=prefetch_factor if workers > 0 else None,
                   collate_fn=collate_windows)
    if contiguous:
        options["batch_sampler"] = ContiguousBatchSampler(len(dataset), batch_size, shuffle, seed, drop_last)
    elif sampler is not None:
        options.update(sampler=sampler, batch_size=batch_size, drop_last=drop_last)
    else:
        sampler = EpochShuffleSampler(len(dataset), seed) if shuffle else None
        options.update(sampler=sampler, batch_size=batch_size, drop_last=drop_last)
    loader = WindowLoader(dataset, **options)
    loader.seed = int(seed)
    # Epoch 0's seeds, without touching the dataset's epoch (a caller may have set it already).
    generator.manual_seed(loader.epoch_seed(0))
    return loader


class IndexBatchLoader:
    """Batches of the windows a sampler yields (default: all, in order), each assembled by the subclass's
    batch(indices); shared by DeviceWindowLoader and distancenet.feature_cache.FeatureLoader. Call set_epoch(epoch)
    before every epoch, as with WindowLoader."""

    def __init__(self, dataset, batch_size, sampler=None, drop_last=False):
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"{type(self).__name__}: batch_size must be a positive int, got {batch_size!r}")
        self.dataset, self.batch_size, self.drop_last = dataset, batch_size, drop_last
        self.sampler = sampler if sampler is not None else range(len(dataset))

    def set_epoch(self, epoch):
        self.dataset.set_epoch(epoch)
        if hasattr(self.sampler, "set_epoch"):
            self.sampler.set_epoch(epoch)

    def __len__(self):
        count = len(self.sampler)
        return count // self.batch_size if self.drop_last else math.ceil(count / self.batch_size)

    def __iter__(self):
        indices = [int(index) for index in self.sampler]
        for begin in range(0, len(indices), self.batch_size):
            batch = indices[begin:begin + self.batch_size]
            if len(batch) < self.batch_size and self.drop_last:
                return
            yield self.batch(batch)

    def batch(self, indices):
        raise NotImplementedError

    def window_fields(self, indices) -> dict:
        """The batch entries besides the inputs, as collate_windows gives them: distance, sequence, start."""
        dataset = self.dataset
        return {"distance": torch.from_numpy(dataset.distances[indices].astype(np.float32)),
                "sequence": [dataset.sequences[dataset._sequence_index[i]] for i in indices],
                "start": torch.from_numpy(dataset._starts[indices].astype(np.int64))}


class DeviceWindowLoader(IndexBatchLoader):
    """Window batches gathered on the GPU from a copy of the dataset's frames in GPU memory.

    The frames of every sequence are uploaded once (uint8: 0.59 MB a 768x256 frame, 8.8 GB for the 14,864 frames
    of paper-a's training sequences); a batch is then one index gather plus the flips, on the device: no worker
    processes, no host copies, no PCIe transfer per step, so the loader cannot be what limits an H100's training
    step. Batches equal make_loader's (the same windows, distances and flips for the same sampler and epoch), with
    frames already on `device`. For GPUs whose memory holds the frames beside the training; `fits` says whether
    it does. Call set_epoch(epoch) before every epoch, as with WindowLoader.
    """

    def __init__(self, dataset, batch_size, sampler=None, device="cuda", drop_last=False):
        super().__init__(dataset, batch_size, sampler, drop_last)
        self.device = torch.device(device)
        cache = dataset.cache
        counts = [cache.num_frames(sequence) for sequence in dataset.sequences]
        width, height = cache.size
        self.frames = torch.empty((sum(counts), 3, height, width), dtype=torch.uint8, device=self.device)
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        for sequence, offset, count in zip(dataset.sequences, offsets, counts):
            # one sequence at a time through the memory map: host memory never holds a second copy of the split
            self.frames[offset:offset + count].copy_(torch.from_numpy(np.asarray(cache.frames(sequence))))
        self._first_frame = torch.from_numpy(offsets[dataset._sequence_index] + dataset._starts).to(self.device)
        self._steps = torch.arange(dataset.window, device=self.device)

    @staticmethod
    def frame_bytes(dataset) -> int:
        width, height = dataset.cache.size
        return sum(dataset.cache.num_frames(s) for s in dataset.sequences) * 3 * height * width

    @classmethod
    def fits(cls, dataset, device, fraction=0.5) -> bool:
        """Whether the frames take at most `fraction` of the device's free memory (the rest is for training)."""
        device = torch.device(device)
        if device.type != "cuda":
            return False
        free, _ = torch.cuda.mem_get_info(device)
        return cls.frame_bytes(dataset) <= fraction * free

    def batch(self, indices):
        index = torch.tensor(indices, dtype=torch.int64)
        frames = self.frames[self._first_frame[index.to(self.device)][:, None] + self._steps]  # (B, T, 3, H, W)
        flips = [slot for slot, i in enumerate(indices) if self.dataset.flipped(i)]
        if flips:
            flips = torch.tensor(flips, device=self.device)
            frames[flips] = frames[flips].flip(-1)
        return {"frames": frames, **self.window_fields(indices)}
