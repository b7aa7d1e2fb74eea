"""Reading the KITTI odometry layout: pose files, traveled distances of frame windows, and image_2 frames.

Layout (Geiger et al. 2012):
    ROOT/sequences/XX/image_2/NNNNNN.png   left colour camera, 10 frames per second
    ROOT/sequences/XX/times.txt            one timestamp (s) per frame
    ROOT/sequences/XX/calib.txt            projection matrices (not needed here)
    ROOT/poses/XX.txt                      one row-major 3x4 [R|t] per frame, in frame 0's coordinates

Sequences 00-10 ship poses; 11-21 do not (they can still be cached and run for inference).
"""

from pathlib import Path

import numpy as np
from PIL import Image

# Downscaling 1241x376 -> 768x256 is a factor of ~1.5-1.6. Pillow's BILINEAR resize widens its triangle kernel by
# the scale factor, so it averages every source pixel (a proper low-pass, no aliasing of lane markings and
# foliage); unlike LANCZOS it does not ring at high-contrast edges, halos the correlation layer would match.
# reducing_gap only takes effect from a factor of 2 up (the 1242-wide sequences to much smaller models).
RESAMPLE = Image.Resampling.BILINEAR
RESAMPLE_NAME = "bilinear"
REDUCING_GAP = 2.0

FRAME_DIGITS = 6


class DataError(ValueError):
    """A data set, cache or split that cannot be used as given; the message names the file and what is wrong."""


def read_poses(path) -> np.ndarray:
    """Poses of a KITTI pose file as an (N, 3, 4) float64 array of [R|t], frame i in frame 0's coordinates.

    Accepts the plain format (12 numbers a line, one line per frame) and the indexed format that odometry
    results use (frame index + 12 numbers, frames may be missing): there row i is frame i and a missing frame
    is all NaN. Blank lines are ignored.
    """
    return _read_poses(path)[0]


def _read_poses(path):
    """(poses, indexed): the poses and whether the file used the frame-index format."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"pose file {path} does not exist")
    rows = {}
    indexed = None
    with open(path, "r") as f:
        for line_number, line in enumerate(f, start=1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) not in (12, 13):
                raise DataError(f"{path}, line {line_number}: expected 12 numbers (a 3x4 pose) or 13 (frame "
                                f"index + pose), got {len(fields)}")
            if indexed is None:
                indexed = len(fields) == 13
            elif indexed != (len(fields) == 13):
                raise DataError(f"{path}, line {line_number}: {len(fields)} numbers, but earlier lines have "
                                f"{13 if indexed else 12}; a file uses one format throughout")
            try:
                numbers = [float(field) for field in fields]
            except ValueError:
                bad = next(field for field in fields if not _is_float(field))
                raise DataError(f"{path}, line {line_number}: {bad!r} is not a number") from None
            if not np.all(np.isfinite(numbers)):
                raise DataError(f"{path}, line {line_number}: the pose contains inf or NaN")
            if indexed:
                frame = numbers[0]
                if frame != int(frame) or frame < 0:
                    raise DataError(f"{path}, line {line_number}: frame index {fields[0]!r} is not a "
                                    "non-negative integer")
                frame = int(frame)
                if frame in rows:
                    raise DataError(f"{path}, line {line_number}: frame {frame} appears twice")
                rows[frame] = numbers[1:]
            else:
                rows[len(rows)] = numbers
    if not rows:
        raise DataError(f"pose file {path} contains no poses")
    poses = np.full((max(rows) + 1, 12), np.nan)
    for frame, numbers in rows.items():
        poses[frame] = numbers
    return poses.reshape(-1, 3, 4), indexed


def _is_float(text):
    try:
        float(text)
        return True
    except ValueError:
        return False


def window_distances(poses, window=10) -> np.ndarray:
    """Traveled distance (m) of every window of `window` consecutive frames: the sum of its window-1 steps.

    distance[s] = sum_{i=s}^{s+window-2} |t[i+1] - t[i]|, the path length, not the displacement |t[s+w-1] - t[s]|
    (they differ in turns). One value per start frame s = 0..N-window; NaN where a window lacks a frame.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (3, 4):
        raise DataError(f"window_distances: poses must have shape (N, 3, 4), got {tuple(poses.shape)}")
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 2:
        raise DataError(f"window_distances: window must be an int >= 2 (a distance needs two frames), got {window!r}")
    if len(poses) < window:
        raise DataError(f"window_distances: {len(poses)} poses are fewer than one window of {window} frames")
    steps = np.linalg.norm(np.diff(poses[:, :, 3], axis=0), axis=1)
    # A sliding sum rather than a difference of cumulative sums: one missing frame must spoil only the windows
    # that contain it, and no rounding builds up over thousands of frames.
    return np.lib.stride_tricks.sliding_window_view(steps, window - 1).sum(axis=1)


def sequence_names(root):
    """Names of the sequences (folders with an image_2 folder) under ROOT/sequences, sorted."""
    root = Path(root)
    folder = root / "sequences"
    if not folder.is_dir():
        raise DataError(f"{root} is not a KITTI odometry folder: {folder} does not exist")
    names = sorted(path.name for path in folder.iterdir() if (path / "image_2").is_dir())
    if not names:
        raise DataError(f"{folder} contains no sequence with an image_2 folder")
    return names


def frame_paths(root, sequence):
    """The image_2 PNGs of a sequence in frame order; the frames must be numbered 0..N-1 without gaps."""
    folder = Path(root) / "sequences" / sequence / "image_2"
    if not folder.is_dir():
        raise DataError(f"sequence {sequence}: {folder} does not exist")
    paths = sorted(folder.glob("*.png"))
    if not paths:
        raise DataError(f"sequence {sequence}: {folder} contains no PNG frames")
    for expected, path in enumerate(paths):
        if not path.stem.isdigit() or int(path.stem) != expected:
            raise DataError(f"sequence {sequence}: expected frame {expected:0{FRAME_DIGITS}d}.png in {folder}, "
                            f"found {path.name} (frames must be numbered 0..N-1 without gaps)")
    return paths


def pose_path(root, sequence):
    """ROOT/poses/XX.txt, or None where the sequence has no poses (KITTI 11-21)."""
    path = Path(root) / "poses" / f"{sequence}.txt"
    return path if path.is_file() else None


def sequence_poses(root, sequence, num_frames):
    """The poses of a sequence padded with NaN to its frame count, or None without a pose file."""
    path = pose_path(root, sequence)
    if path is None:
        return None
    poses, indexed = _read_poses(path)
    # Only the indexed format may leave out frames (at the end too); a plain file has a line per frame.
    if len(poses) > num_frames or (len(poses) < num_frames and not indexed):
        raise DataError(f"{path}: {len(poses)} poses but sequence {sequence} has {num_frames} frames")
    if len(poses) < num_frames:
        poses = np.concatenate([poses, np.full((num_frames - len(poses), 3, 4), np.nan)])
    return poses


def read_times(root, sequence, num_frames):
    """Timestamps (s) from times.txt, or None where the file is absent."""
    path = Path(root) / "sequences" / sequence / "times.txt"
    if not path.is_file():
        return None
    try:
        times = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as error:
        raise DataError(f"{path}: not a list of timestamps ({error})") from None
    if len(times) != num_frames:
        raise DataError(f"{path}: {len(times)} timestamps but sequence {sequence} has {num_frames} frames")
    return times


def load_frame(path, size, expected_source_size=None) -> np.ndarray:
    """One image_2 frame resized to size=(W, H), as uint8 (3, H, W).

    The frame must be 8-bit RGB (image_2 is the colour camera; a grayscale image_0/1 frame here means a wrong
    folder) and, when expected_source_size is given, of that (W, H): a sequence has one camera resolution.
    """
    try:
        with Image.open(path) as image:
            if image.mode != "RGB":
                raise DataError(f"{path}: expected an 8-bit RGB image, got mode {image.mode!r}")
            if expected_source_size is not None and image.size != tuple(expected_source_size):
                raise DataError(f"{path}: expected {expected_source_size[0]}x{expected_source_size[1]} like the "
                                f"sequence's first frame, got {image.size[0]}x{image.size[1]}")
            if image.size != tuple(size):
                image = image.resize(tuple(size), RESAMPLE, reducing_gap=REDUCING_GAP)
            array = np.asarray(image, dtype=np.uint8)
    except DataError:
        raise
    except (OSError, SyntaxError) as error:  # Pillow's errors for unreadable or truncated files
        raise DataError(f"{path}: cannot read the image ({error})") from None
    return array.transpose(2, 0, 1)


def source_size(path):
    """(W, H) of an image without decoding it."""
    try:
        with Image.open(path) as image:
            return image.size
    except OSError as error:
        raise DataError(f"{path}: cannot read the image ({error})") from None
