"""DistanceNet's data: KITTI odometry reading, the preprocessing cache, window datasets and loaders, splits."""

from .cache import Cache, open_cache, prepare_cache, write_cache
from .dataset import (ContiguousBatchSampler, DeviceWindowLoader, EpochShuffleSampler, WindowDataset, WindowLoader,
                      make_loader)
from .kitti import DataError, read_poses, window_distances
from .splits import SPLITS, resolve_split

__all__ = ["Cache", "ContiguousBatchSampler", "DataError", "DeviceWindowLoader", "EpochShuffleSampler", "SPLITS",
           "WindowDataset", "WindowLoader", "make_loader", "open_cache", "prepare_cache", "read_poses", "resolve_split",
           "window_distances", "write_cache"]
