"""Training from cached frozen features: the frozen prefix's output computed once per pair of frames.

The paper trains DistanceNet with FlowNetC's conv1..conv3_1 frozen (presets.py), and every window of 10 frames
shares 8 of its 9 pairs with its neighbours, so a training epoch recomputes the same trunk, correlation and conv3_1
outputs about 9 times (and 200 epochs, 1800 times). They are a function of the pair (and of the window's flip)
alone: FrozenFeatureCache computes them once for every consecutive pair of the training sequences, unflipped and
flipped where the dataset flips, and training then runs conv4 onwards, the LSTM and the loss on gathered features.
Gradients are unchanged (nothing before the frozen prefix's end is trained); the values are the same computation
in a different batch composition (float rounding of the convolution algorithms aside).

Size: one pair's conv3_1 output is 256 x 32 x 48 at 768x256 (786 KB in bfloat16), so paper-a's 14,864 training
frames take 11.7 GB per flip state, 23.4 GB with flips: GPU memory on an 80 GB card, host memory otherwise.
"""

import numpy as np
import torch

from .amp import autocast
from .data.dataset import IndexBatchLoader


class FrozenFeatureCache:
    """encoder.pair_features(..., last=encoder.cacheable_layer()) for every consecutive pair of `dataset`'s
    sequences (a WindowDataset), and flipped where dataset.flip_prob > 0; gather() assembles a batch of windows.

    storage: where the features live ("cuda", "cpu"); device: where gather() delivers them. dtype follows what the
    prefix computes under `autocast_dtype` (None: float32)."""

    def __init__(self, model, dataset, device, storage=None, autocast_dtype=None, chunk=32, progress=False):
        encoder = model.encoder
        self.layer = encoder.cacheable_layer()
        if self.layer is None:
            raise ValueError(f"FrozenFeatureCache: the {model.preset} model's frozen prefix ({model.config['frozen']}) "
                             "does not reach a pairwise layer (FlowNetC: conv1..conv3_1 frozen); nothing to cache")
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"FrozenFeatureCache: chunk must be a positive int (pairs per pass), got {chunk!r}")
        self.device = _indexed(torch.device(device))
        self.storage = _indexed(torch.device(storage)) if storage is not None else self.device
        self.dataset, self.window = dataset, dataset.window
        self.flips = (False, True) if dataset.flip_prob > 0 else (False,)
        self.channels_last = encoder.channels_last
        cache = dataset.cache
        pair_counts = [cache.num_frames(sequence) - 1 for sequence in dataset.sequences]
        self.num_pairs = sum(pair_counts)
        offsets = np.concatenate([[0], np.cumsum(pair_counts)[:-1]]).astype(np.int64)
        # pair t of window i is _first_pair[i] + t: windows never cross a sequence's end
        self._first_pair = torch.from_numpy(offsets[dataset._sequence_index] + dataset._starts)
        self._steps = torch.arange(self.window - 1)

        self.features = None
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=self.num_pairs * len(self.flips), unit="pair", desc="frozen features", leave=False)
        was_training = model.training
        model.eval()  # the frozen layers behave the same either way (their norms stay in eval); this is for safety
        try:
            with torch.no_grad(), autocast(self.device, autocast_dtype):
                for sequence, offset, count in zip(dataset.sequences, offsets, pair_counts):
                    frames = cache.frames(sequence)
                    for begin in range(0, count, chunk):
                        end = min(begin + chunk, count)
                        block = model.normalize(torch.from_numpy(np.asarray(frames[begin:end + 1])))
                        for flip_index, flip in enumerate(self.flips):
                            images = block.flip(-1) if flip else block
                            out = encoder.pair_features(images[None], last=self.layer)  # (end - begin, C, h, w)
                            self._store(flip_index, offset + begin, out)
                            if bar is not None:
                                bar.update(end - begin)
        finally:
            model.train(was_training)
            if bar is not None:
                bar.close()

    def _store(self, flip_index, first, out):
        if self.features is None:
            # the pair's features in the layout the rest of the encoder runs in: no conversion per gather
            _, channels, height, width = out.shape
            shape = (height, width, channels) if self.channels_last else (channels, height, width)
            self.feature_shape = (channels, height, width)
            self.features = torch.empty((len(self.flips), self.num_pairs, *shape), dtype=out.dtype,
                                        device=self.storage)
        if self.channels_last:
            out = out.permute(0, 2, 3, 1)
        self.features[flip_index, first:first + out.shape[0]] = out.to(self.storage)

    @staticmethod
    def nbytes(model, dataset, dtype=torch.float32) -> int:
        """What the cache of `dataset` would take, from the model's shapes (without computing anything)."""
        last = model.encoder.cacheable_layer()
        if last is None:
            return 0
        channels, height, width = model.encoder.layer_output_shape(last)
        pairs = sum(dataset.cache.num_frames(s) - 1 for s in dataset.sequences)
        flips = 2 if dataset.flip_prob > 0 else 1
        return flips * pairs * channels * height * width * dtype.itemsize

    def gather(self, indices, flipped=None) -> torch.Tensor:
        """The cached features of windows `indices` (dataset indices) -> (len * (T-1), C, h, w) on `device`, pair t
        of the n-th window at n(T-1) + t, as model(prefix_features=...) takes them. flipped: per window (default:
        the dataset's flips this epoch)."""
        indices = torch.as_tensor(indices, dtype=torch.int64)
        if flipped is None:
            flipped = [self.dataset.flipped(int(i)) for i in indices]
        flipped = torch.as_tensor(flipped, dtype=torch.int64)
        if flipped.any() and len(self.flips) == 1:
            raise ValueError("FrozenFeatureCache.gather: flipped windows asked of a cache built without flips "
                             "(dataset.flip_prob was 0)")
        pairs = (self._first_pair[indices][:, None] + self._steps).flatten()
        flip = flipped[:, None].expand(-1, self.window - 1).flatten()
        if self.storage.type == "cuda":
            pairs, flip = pairs.to(self.storage), flip.to(self.storage)
        out = self.features[flip, pairs]
        if out.device != self.device:
            pinned = out.device.type == "cpu" and self.device.type == "cuda"
            out = (out.pin_memory() if pinned else out).to(self.device, non_blocking=pinned)
        return out.permute(0, 3, 1, 2) if self.channels_last else out


def _indexed(device: torch.device) -> torch.device:
    """'cuda' as the device it stands for now ('cuda:0', ...), so that it compares equal to its tensors' device."""
    if device.type == "cuda" and device.index is None:
        return torch.device("cuda", torch.cuda.current_device())
    return device


class FeatureLoader(IndexBatchLoader):
    """Batches of cached features for the windows a sampler yields: dict(features (B(T-1), C, h, w) on the cache's
    device, distance (B,), sequence [B], start (B,)), the same windows and flips as make_loader's batches for the
    same sampler and epoch. Call set_epoch(epoch) before every epoch."""

    def __init__(self, cache: FrozenFeatureCache, batch_size, sampler=None, drop_last=False):
        super().__init__(cache.dataset, batch_size, sampler, drop_last)
        self.cache = cache

    def batch(self, indices):
        return {"features": self.cache.gather(indices), **self.window_fields(indices)}

