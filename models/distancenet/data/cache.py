"""The preprocessing cache: every frame decoded and resized once, memory-mapped at training time.

Layout of a cache folder:
    CACHE/XX.npy      uint8 (N, 3, H, W): the frames of sequence XX at the model size, channel-first so that a
                      window is the slice [s:s+T] of the memory map, handed to torch without a copy
    CACHE/index.json  format version, size (W, H), resize settings, per sequence: frame count, array bytes, poses,
                      timestamps, 10-frame distances, and a fingerprint of the source files

A cache is built in CACHE.tmp-xxxx beside its destination and renamed into place when complete, so a killed
run never leaves a folder named CACHE; index.json is written last. open_cache refuses a cache whose files do
not match its index (missing, truncated, wrong shape or dtype, bad JSON) or whose source changed since.
"""

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from . import kitti
from .kitti import DataError

CACHE_FORMAT = "distancenet-frame-cache"
CACHE_VERSION = 1
INDEX_NAME = "index.json"
DEFAULT_WINDOW = 10
DEFAULT_SIZE = (768, 256)


class Cache:
    """A validated cache: frames(sequence) is a read-only-on-disk memory map, opened lazily per process.

    Pickling (DataLoader workers under spawn/forkserver) sends only the index, never the mapped frames; each
    worker maps the files itself and shares the page cache with every other.
    """

    def __init__(self, path, index):
        self.path = Path(path)
        self.index = index
        self._arrays = {}

    @property
    def size(self):
        """(W, H) of the cached frames."""
        return tuple(self.index["size"])

    @property
    def sequences(self):
        return sorted(self.index["sequences"])

    @property
    def fingerprint(self):
        return self.index["source"]["fingerprint"]

    def _entry(self, sequence):
        try:
            return self.index["sequences"][sequence]
        except KeyError:
            raise DataError(f"cache {self.path} has no sequence {sequence!r}; it has {self.sequences}") from None

    def num_frames(self, sequence):
        return self._entry(sequence)["frames"]

    def frames(self, sequence) -> np.ndarray:
        """uint8 (N, 3, H, W) memory map of a sequence's frames.

        Mapped copy-on-write: slices are writable numpy arrays (torch.from_numpy needs that) while the file is
        never modified; the pages stay shared with the page cache until someone writes to them.
        """
        array = self._arrays.get(sequence)
        if array is None:
            array = np.load(self.path / self._entry(sequence)["file"], mmap_mode="c", allow_pickle=False)
            self._arrays[sequence] = array
        return array

    def poses(self, sequence):
        """(N, 3, 4) float64 poses (NaN for frames without one), or None for a sequence without poses."""
        rows = self._entry(sequence)["poses"]
        if rows is None:
            return None
        return np.array([[np.nan] * 12 if row is None else row for row in rows], dtype=np.float64).reshape(-1, 3, 4)

    def has_poses(self, sequence):
        return self._entry(sequence)["poses"] is not None

    def times(self, sequence):
        times = self._entry(sequence)["times"]
        return None if times is None else np.asarray(times, dtype=np.float64)

    def distances(self, sequence, window=DEFAULT_WINDOW):
        """Traveled distance of every window (NaN where a frame lacks a pose), or None without poses."""
        poses = self.poses(sequence)
        return None if poses is None else kitti.window_distances(poses, window)

    def __getstate__(self):
        return {"path": self.path, "index": self.index, "_arrays": {}}

    def __repr__(self):
        return (f"Cache({str(self.path)!r}, sequences={self.sequences}, size={self.size[0]}x{self.size[1]}, "
                f"frames={sum(self.num_frames(s) for s in self.sequences)})")


# ---------------------------------------------------------------------------------------------------- building

def prepare_cache(kitti_root, out, size=DEFAULT_SIZE, sequences=None, progress=True, rebuild=False,
                  workers=None) -> Path:
    """Decode and resize every frame of a KITTI-layout root once into the cache folder `out`; returns out.

    size: (W, H) of the model input. sequences: names to cache (default: every sequence under ROOT/sequences;
    those without a pose file are cached for inference, without distances). An existing cache at `out` built
    from the same source files and settings is reused as is; a stale or corrupt one raises DataError unless
    rebuild=True. workers: decoding threads (Pillow releases the GIL while decoding and resizing).
    """
    kitti_root = Path(kitti_root)
    out = Path(out)
    size = _check_size(size)
    available = kitti.sequence_names(kitti_root)
    if sequences is None:
        sequences = available
    else:
        sequences = sorted({str(sequence) for sequence in sequences})
        missing = sorted(set(sequences) - set(available))
        if missing:
            raise DataError(f"sequences {missing} are not in {kitti_root / 'sequences'}; available: {available}")
    frames_of = {sequence: kitti.frame_paths(kitti_root, sequence) for sequence in sequences}
    source = source_fingerprint(kitti_root, frames_of, size)

    if out.exists() and not rebuild:
        try:
            existing = open_cache(out, check_source=False)
        except DataError as error:
            raise DataError(f"{error}; pass rebuild=True (distancenet prepare --rebuild) to rebuild it") from None
        if existing.fingerprint == source["fingerprint"]:
            return out
        changed = _changed_sequences(existing.index["source"]["sequences"], source["sequences"])
        raise DataError(f"cache {out} is stale: it was built from other source files or settings ({changed}); "
                        "pass rebuild=True (distancenet prepare --rebuild) to rebuild it")

    def fill(folder):
        entries = {}
        total = sum(len(paths) for paths in frames_of.values())
        with _progress_bar(total, progress) as bar, ThreadPoolExecutor(workers or min(8, os.cpu_count() or 1)) as pool:
            for sequence, paths in frames_of.items():
                bar.set_description(f"caching {sequence}")
                entries[sequence] = _cache_sequence(kitti_root, sequence, paths, size, folder, pool, bar)
        _write_index(folder, size, source, entries)

    _build_atomically(out, fill)
    return out


def write_cache(out, frames, poses=None, times=None, rebuild=False) -> Path:
    """A cache from arrays already at the model size: frames {sequence: uint8 (N, 3, H, W)}, poses {sequence:
    (N, 3, 4) or None}. For data that never existed as PNGs (benchmarks, tests); same format and checks."""
    out = Path(out)
    if not frames:
        raise DataError("write_cache: frames is empty; expected {sequence: uint8 array (N, 3, H, W)}")
    poses = poses or {}
    times = times or {}
    shapes = {name: np.shape(array) for name, array in frames.items()}
    first = next(iter(shapes.values()))
    for name, shape in shapes.items():
        if len(shape) != 4 or shape[1] != 3 or shape[2:] != first[2:]:
            raise DataError(f"write_cache: frames[{name!r}] must be (N, 3, H, W) like the others, got {shape}")
        if np.asarray(frames[name][:0]).dtype != np.uint8:
            raise DataError(f"write_cache: frames[{name!r}] must be uint8, got {np.asarray(frames[name][:0]).dtype}")
    size = (first[3], first[2])
    if out.exists() and not rebuild:
        raise DataError(f"write_cache: {out} exists; pass rebuild=True to replace it")
    content = hashlib.sha256()
    for name in sorted(frames):
        content.update(f"{name} {shapes[name]}".encode())
        # Hashing every byte of large arrays is slow: the first and last frame identify random test data well.
        content.update(np.ascontiguousarray(frames[name][:1]).tobytes())
        content.update(np.ascontiguousarray(frames[name][-1:]).tobytes())
    source = {"root": None, "fingerprint": content.hexdigest(),
              "sequences": {name: content.hexdigest() for name in frames}}

    def fill(folder):
        entries = {}
        for name in sorted(frames):
            array = np.lib.format.open_memmap(folder / f"{name}.npy", mode="w+", dtype=np.uint8, shape=shapes[name])
            for start in range(0, shapes[name][0], 64):  # bounded memory for memmapped or generated input
                array[start:start + 64] = frames[name][start:start + 64]
            array.flush()
            del array
            entries[name] = _entry(folder, name, shapes[name][0], size, poses.get(name), times.get(name))
        _write_index(folder, size, source, entries)

    _build_atomically(out, fill)
    return out


def _cache_sequence(root, sequence, paths, size, folder, pool, bar):
    source_size = kitti.source_size(paths[0])
    poses = kitti.sequence_poses(root, sequence, len(paths))
    times = kitti.read_times(root, sequence, len(paths))
    width, height = size
    array = np.lib.format.open_memmap(folder / f"{sequence}.npy", mode="w+", dtype=np.uint8,
                                      shape=(len(paths), 3, height, width))
    for i, frame in enumerate(pool.map(lambda path: kitti.load_frame(path, size, source_size), paths)):
        array[i] = frame
        bar.update(1)
    array.flush()
    del array
    entry = _entry(folder, sequence, len(paths), size, poses, times)
    entry["source_size"] = list(source_size)
    return entry


def _entry(folder, sequence, num_frames, size, poses, times):
    file = f"{sequence}.npy"
    entry = {"file": file, "frames": int(num_frames), "bytes": (folder / file).stat().st_size,
             "poses": None, "times": None, "distances": None}
    if poses is not None:
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 12)
        if len(poses) != num_frames:
            raise DataError(f"sequence {sequence}: {len(poses)} poses for {num_frames} frames")
        # JSON has no NaN: a frame without a pose is null.
        entry["poses"] = [None if np.isnan(row).any() else row.tolist() for row in poses]
        if num_frames >= DEFAULT_WINDOW:
            distances = kitti.window_distances(poses.reshape(-1, 3, 4), DEFAULT_WINDOW)
            entry["distances"] = {"window": DEFAULT_WINDOW,
                                  "values": [None if np.isnan(d) else round(float(d), 6) for d in distances]}
    if times is not None:
        entry["times"] = [float(t) for t in times]
    return entry


def _write_index(folder, size, source, entries):
    index = {"format": CACHE_FORMAT, "version": CACHE_VERSION, "size": list(size),
             "resample": kitti.RESAMPLE_NAME, "reducing_gap": kitti.REDUCING_GAP, "source": source,
             "sequences": entries}
    with open(folder / INDEX_NAME, "w") as f:
        json.dump(index, f)
        f.flush()
        os.fsync(f.fileno())


def _build_atomically(out, fill):
    """Run fill(folder) on a fresh temporary folder beside `out`, then rename it to `out`.

    On any failure, Ctrl-C included, the temporary folder is removed; only a hard kill leaves one behind, and
    its name (CACHE.tmp-xxxx) is never mistaken for the cache.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{out.name}.tmp-", dir=out.parent))
    try:
        fill(tmp)
        if out.exists():
            _check_replaceable(out)
        swap_in_directory(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def swap_in_directory(staging: Path, out: Path) -> None:
    """Put the finished folder `staging` at `out`, replacing what is there with renames only, so a reader sees the
    old folder or the new one, never a half-written one."""
    if out.exists():
        retired = Path(tempfile.mkdtemp(prefix=f"{out.name}.old-", dir=out.parent))
        os.replace(out, retired / out.name)
        os.replace(staging, out)
        shutil.rmtree(retired, ignore_errors=True)
    else:
        os.replace(staging, out)


def _check_replaceable(out):
    """Refuse to delete a folder that is not a cache: a mistyped --out must never cost someone their files."""
    if not out.is_dir():
        raise DataError(f"{out} exists and is not a cache folder; choose another --out")
    foreign = [path.name for path in out.iterdir() if path.name != INDEX_NAME and path.suffix != ".npy"]
    if foreign:
        raise DataError(f"{out} exists and holds files a cache does not ({foreign[:5]}); not replacing it")


def _check_size(size):
    if (not isinstance(size, (tuple, list)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in size)):
        raise DataError(f"size must be (W, H), two positive ints, e.g. (768, 256); got {size!r}")
    return int(size[0]), int(size[1])


class _NoBar:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n=1):
        pass

    def set_description(self, text):
        pass


def _progress_bar(total, enabled):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="frame")


# ---------------------------------------------------------------------------------------------- fingerprints

def source_fingerprint(root, frames_of, size):
    """sha256 of what a cache was built from: the names, sizes and mtimes of every frame, pose and times file
    of each sequence, and the resize settings. Cheap (stat only), so it can be checked at every open."""
    root = Path(root)
    settings = f"{CACHE_FORMAT} v{CACHE_VERSION} size={size[0]}x{size[1]} resample={kitti.RESAMPLE_NAME} " \
               f"reducing_gap={kitti.REDUCING_GAP}"
    per_sequence = {}
    for sequence, paths in sorted(frames_of.items()):
        digest = hashlib.sha256(settings.encode())
        extra = [kitti.pose_path(root, sequence), root / "sequences" / sequence / "times.txt"]
        for path in list(paths) + [path for path in extra if path is not None and path.is_file()]:
            stat = path.stat()
            digest.update(f"{path.relative_to(root)}\t{stat.st_size}\t{stat.st_mtime_ns}\n".encode())
        per_sequence[sequence] = digest.hexdigest()
    overall = hashlib.sha256(settings.encode())
    for sequence, digest in per_sequence.items():
        overall.update(f"{sequence} {digest}\n".encode())
    return {"root": str(root.resolve()), "fingerprint": overall.hexdigest(), "sequences": per_sequence}


def _changed_sequences(old, new):
    changed = sorted(s for s in set(old) & set(new) if old[s] != new[s])
    parts = []
    if changed:
        parts.append(f"changed: {changed}")
    if set(new) - set(old):
        parts.append(f"not cached: {sorted(set(new) - set(old))}")
    if set(old) - set(new):
        parts.append(f"not requested or gone: {sorted(set(old) - set(new))}")
    return "; ".join(parts) or "resize settings changed"


# ----------------------------------------------------------------------------------------------------- opening

def open_cache(path, check_source=True) -> Cache:
    """Open and validate a cache folder; raise DataError naming what is wrong rather than return a bad cache.

    Checks: index.json parses and is of this format and version; every sequence's array file exists, has the
    recorded byte count (catches truncation), and is uint8 (N, 3, H, W) as recorded. With check_source, a cache
    built from a KITTI root that still exists is compared against the root's current files (stale -> DataError);
    a cache moved away from its source cannot be checked, and a warning says so.
    """
    path = Path(path)
    hint = "rebuild it with distancenet prepare --rebuild"
    index_path = path / INDEX_NAME
    if not path.is_dir():
        raise DataError(f"cache {path} does not exist (build it with distancenet prepare)")
    if not index_path.is_file():
        raise DataError(f"cache {path} has no {INDEX_NAME}: it is incomplete or not a cache; {hint}")
    try:
        with open(index_path) as f:
            index = json.load(f)
        if index.get("format") != CACHE_FORMAT:
            raise DataError(f"cache {path}: {INDEX_NAME} is not a {CACHE_FORMAT} index; {hint}")
        if index.get("version") != CACHE_VERSION:
            raise DataError(f"cache {path} has format version {index.get('version')}, this code reads "
                            f"{CACHE_VERSION}; {hint}")
        width, height = index["size"]
        entries = index["sequences"]
        source = index["source"]
        source["fingerprint"], source["sequences"]
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DataError(f"cache {path}: {INDEX_NAME} is not valid JSON ({error}); {hint}") from None
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise DataError(f"cache {path}: {INDEX_NAME} lacks or garbles an entry ({error!r}); {hint}") from None
    if not entries:
        raise DataError(f"cache {path} contains no sequences; {hint}")
    for sequence, entry in entries.items():
        file = path / entry["file"]
        if not file.is_file():
            raise DataError(f"cache {path}: {file.name} of sequence {sequence} is missing; {hint}")
        if file.stat().st_size != entry["bytes"]:
            raise DataError(f"cache {path}: {file.name} has {file.stat().st_size} bytes, the index records "
                            f"{entry['bytes']} (truncated or overwritten); {hint}")
        try:
            array = np.load(file, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as error:
            raise DataError(f"cache {path}: {file.name} is not a readable .npy array ({error}); {hint}") from None
        expected = (entry["frames"], 3, height, width)
        if array.dtype != np.uint8 or array.shape != expected:
            raise DataError(f"cache {path}: {file.name} is {array.dtype} {array.shape}, expected uint8 "
                            f"{expected}; {hint}")
        del array
        if entry["poses"] is not None and len(entry["poses"]) != entry["frames"]:
            raise DataError(f"cache {path}: sequence {sequence} has {len(entry['poses'])} poses for "
                            f"{entry['frames']} frames; {hint}")
    cache = Cache(path, index)
    if check_source and source.get("root") is not None:
        _check_source(cache)
    return cache


def _check_source(cache):
    root = Path(cache.index["source"]["root"])
    if not (root / "sequences").is_dir():
        warnings.warn(f"cache {cache.path}: its source {root} is not present, so the cache cannot be checked "
                      "for staleness; using it as built", stacklevel=3)
        return
    try:
        frames_of = {sequence: kitti.frame_paths(root, sequence) for sequence in cache.sequences}
    except DataError as error:
        raise DataError(f"cache {cache.path} is stale: its source changed ({error}); rebuild it with "
                        "distancenet prepare --rebuild") from None
    current = source_fingerprint(root, frames_of, cache.size)
    if current["fingerprint"] != cache.fingerprint:
        changed = _changed_sequences(cache.index["source"]["sequences"], current["sequences"])
        raise DataError(f"cache {cache.path} is stale: its source {root} changed since it was built ({changed}); "
                        "rebuild it with distancenet prepare --rebuild")
