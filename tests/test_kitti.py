"""KITTI reading: pose files, traveled distances of windows, frames, and the splits."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from distancenet.data import SPLITS, DataError, read_poses, resolve_split, window_distances
from distancenet.data import kitti


def pose_rows(positions):
    """Plain-format pose rows (identity rotation) at the given camera positions (N, 3)."""
    rows = np.tile(np.eye(3, 4), (len(positions), 1, 1))
    rows[:, :, 3] = positions
    return rows.reshape(len(positions), 12)


def write_kitti(root, frames=None, image_size=(40, 12), speed=1.0, mode="RGB", seed=0, poses=True):
    """A tiny KITTI-layout folder: frames {sequence: count}, random images, straight-line motion of `speed`
    metres per frame along z (sequence i at speed*(i+1)), plain pose files for the sequences in `poses`."""
    root = Path(root)
    frames = frames or {"00": 12}
    rng = np.random.default_rng(seed)
    for i, (sequence, count) in enumerate(sorted(frames.items())):
        folder = root / "sequences" / sequence / "image_2"
        folder.mkdir(parents=True)
        channels = (image_size[1], image_size[0]) + ((3,) if mode == "RGB" else ())
        for frame in range(count):
            Image.fromarray(rng.integers(0, 256, channels, dtype=np.uint8), mode).save(folder / f"{frame:06d}.png")
        np.savetxt(folder.parent / "times.txt", np.arange(count) * 0.1)
        (folder.parent / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\n")
        if poses is True or (poses and sequence in poses):
            (root / "poses").mkdir(exist_ok=True)
            positions = np.zeros((count, 3))
            positions[:, 2] = np.arange(count) * speed * (i + 1)
            np.savetxt(root / "poses" / f"{sequence}.txt", pose_rows(positions), fmt="%.9e")
    return root


# ------------------------------------------------------------------------------------------------- poses

def test_read_poses_plain(tmp_path):
    positions = np.random.default_rng(1).normal(size=(5, 3))
    np.savetxt(tmp_path / "p.txt", pose_rows(positions))
    poses = read_poses(tmp_path / "p.txt")
    assert poses.shape == (5, 3, 4) and poses.dtype == np.float64
    np.testing.assert_allclose(poses[:, :, 3], positions)
    np.testing.assert_allclose(poses[:, :, :3], np.tile(np.eye(3), (5, 1, 1)))


def test_read_poses_indexed_leaves_missing_frames_nan(tmp_path):
    rows = pose_rows(np.arange(12.0).reshape(4, 3))
    frames = [0, 1, 3, 6]
    with open(tmp_path / "p.txt", "w") as f:
        for frame, row in zip(frames, rows):
            f.write(f"{frame} " + " ".join(map(str, row)) + "\n")
    poses = read_poses(tmp_path / "p.txt")
    assert poses.shape == (7, 3, 4)
    assert [bool(np.isnan(p).all()) for p in poses] == [False, False, True, False, True, True, False]
    np.testing.assert_allclose(poses[6, :, 3], [9.0, 10.0, 11.0])


@pytest.mark.parametrize("line, message", [
    ("1 2 3", "line 2: expected 12 numbers"),
    (" ".join(["1"] * 11 + ["x1"]), "line 2: 'x1' is not a number"),
    (" ".join(["1"] * 11 + ["nan"]), "line 2: the pose contains inf or NaN"),
    ("0 " + " ".join(["1"] * 12), "line 2: 13 numbers, but earlier lines have 12"),
])
def test_read_poses_bad_line_names_file_and_line(tmp_path, line, message):
    path = tmp_path / "bad.txt"
    path.write_text(" ".join(["0"] * 12) + "\n" + line + "\n")
    with pytest.raises(DataError, match=message) as error:
        read_poses(path)
    assert "bad.txt" in str(error.value)


def test_read_poses_indexed_errors(tmp_path):
    row = " ".join(["0"] * 12)
    (tmp_path / "dup.txt").write_text(f"0 {row}\n0 {row}\n")
    with pytest.raises(DataError, match="line 2: frame 0 appears twice"):
        read_poses(tmp_path / "dup.txt")
    (tmp_path / "frac.txt").write_text(f"1.5 {row}\n")
    with pytest.raises(DataError, match="not a non-negative integer"):
        read_poses(tmp_path / "frac.txt")
    (tmp_path / "empty.txt").write_text("\n\n")
    with pytest.raises(DataError, match="contains no poses"):
        read_poses(tmp_path / "empty.txt")
    with pytest.raises(DataError, match="does not exist"):
        read_poses(tmp_path / "absent.txt")


# --------------------------------------------------------------------------------------------- distances

def test_window_distances_is_path_length_not_displacement():
    # An L-shaped path: 3 m along x, then 4 m along z; displacement 5 m, traveled 7 m.
    positions = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [3, 0, 2], [3, 0, 4]], dtype=float)
    poses = pose_rows(positions).reshape(-1, 3, 4)
    np.testing.assert_allclose(window_distances(poses, window=6), [7.0])
    np.testing.assert_allclose(window_distances(poses, window=3), [2.0, 2.0, 3.0, 4.0])


def test_window_distances_random_walk_matches_direct_sum():
    positions = np.cumsum(np.random.default_rng(2).normal(size=(40, 3)), axis=0)
    distances = window_distances(pose_rows(positions).reshape(-1, 3, 4), window=10)
    assert distances.shape == (31,)
    for start in (0, 7, 30):
        expected = sum(np.linalg.norm(positions[i + 1] - positions[i]) for i in range(start, start + 9))
        assert distances[start] == pytest.approx(expected)


def test_window_distances_nan_only_where_a_frame_is_missing():
    poses = pose_rows(np.arange(60.0).reshape(20, 3)).reshape(-1, 3, 4)
    poses[12] = np.nan
    distances = window_distances(poses, window=5)
    assert np.isnan(distances).nonzero()[0].tolist() == [8, 9, 10, 11, 12]


def test_window_distances_errors():
    poses = pose_rows(np.zeros((5, 3))).reshape(-1, 3, 4)
    with pytest.raises(DataError, match="5 poses are fewer than one window of 10"):
        window_distances(poses, window=10)
    with pytest.raises(DataError, match="window must be an int >= 2"):
        window_distances(poses, window=1)
    with pytest.raises(DataError, match=r"shape \(N, 3, 4\)"):
        window_distances(np.zeros((5, 12)))


def test_real_kitti_window_distances(kitti_shared):
    lines = {"00": 4541, "01": 1101, "04": 271, "10": 1201}
    longest = {"00": 12.0, "01": 24.6}
    for sequence, count in lines.items():
        poses = read_poses(kitti_shared / "poses" / f"{sequence}.txt")
        distances = window_distances(poses)
        assert len(distances) == count - 9 and np.isfinite(distances).all() and (distances >= 0).all()
        if sequence in longest:
            assert distances.max() == pytest.approx(longest[sequence], abs=0.05)
    # The splits leave out 01 because its windows exceed the head's 15.5 m; the others fit.
    for sequence in sorted(set(SPLITS["paper-a"]["train"] + SPLITS["paper-a"]["test"])):
        assert window_distances(read_poses(kitti_shared / "poses" / f"{sequence}.txt")).max() < 15.5


def test_real_indexed_result_file(kitti_shared):
    path = kitti_shared / "example_results" / "example_0" / "09.txt"
    if not path.is_file():
        pytest.skip("example_results are not present")
    poses = read_poses(path)
    assert poses.shape[1:] == (3, 4)
    missing = np.isnan(poses).all(axis=(1, 2))
    assert np.isnan(window_distances(poses)).sum() >= missing.sum() > 0


# ------------------------------------------------------------------------------------------------ frames

def test_frames_and_resize(tmp_path):
    root = write_kitti(tmp_path, {"00": 3})
    paths = kitti.frame_paths(root, "00")
    assert [p.name for p in paths] == ["000000.png", "000001.png", "000002.png"]
    frame = kitti.load_frame(paths[0], (20, 8))
    assert frame.shape == (3, 8, 20) and frame.dtype == np.uint8
    # A uniform image must stay uniform through the filter: no ringing, no shift of the mean.
    Image.new("RGB", (40, 12), (10, 200, 90)).save(paths[1])
    np.testing.assert_array_equal(kitti.load_frame(paths[1], (20, 8)), np.array([10, 200, 90])[:, None, None]
                                  * np.ones((3, 8, 20), dtype=np.uint8))
    # The model size itself is read as is, channel-first.
    direct = np.asarray(Image.open(paths[2])).transpose(2, 0, 1)
    np.testing.assert_array_equal(kitti.load_frame(paths[2], (40, 12)), direct)


def test_bad_frames_name_the_file(tmp_path):
    root = write_kitti(tmp_path, {"00": 3})
    paths = kitti.frame_paths(root, "00")
    Image.new("L", (40, 12)).save(paths[1])
    with pytest.raises(DataError, match=r"000001\.png: expected an 8-bit RGB image, got mode 'L'"):
        kitti.load_frame(paths[1], (20, 8))
    Image.new("RGB", (41, 12)).save(paths[2])
    with pytest.raises(DataError, match=r"000002\.png: expected 40x12 like the sequence's first frame, got 41x12"):
        kitti.load_frame(paths[2], (20, 8), expected_source_size=(40, 12))
    paths[0].write_bytes(b"not a png")
    with pytest.raises(DataError, match=r"000000\.png: cannot read the image"):
        kitti.load_frame(paths[0], (20, 8))


def test_layout_errors(tmp_path):
    with pytest.raises(DataError, match="is not a KITTI odometry folder"):
        kitti.sequence_names(tmp_path)
    root = write_kitti(tmp_path / "k", {"00": 4})
    (root / "sequences" / "00" / "image_2" / "000002.png").unlink()
    with pytest.raises(DataError, match="expected frame 000002.png .* found 000003.png"):
        kitti.frame_paths(root, "00")
    with pytest.raises(DataError, match="sequence 07: .* does not exist"):
        kitti.frame_paths(root, "07")


def test_pose_count_must_match_frames(tmp_path):
    root = write_kitti(tmp_path, {"00": 5})
    with pytest.raises(DataError, match="5 poses but sequence 00 has 6 frames"):
        kitti.sequence_poses(root, "00", 6)
    assert kitti.sequence_poses(root, "00", 5).shape == (5, 3, 4)


# ------------------------------------------------------------------------------------------------ splits

def test_paper_splits():
    available = [f"{i:02d}" for i in range(22)]
    for name in ("paper-a", "paper-b"):
        split = resolve_split(name, available)
        assert not set(split["train"]) & set(split["test"])
        assert "01" not in split["train"] + split["test"]
    assert resolve_split("paper-b", available)["test"] == ["09", "10"]
    assert resolve_split("paper-a", range(11))["train"] == ["00", "02", "08", "09"]


def test_split_errors():
    with pytest.raises(DataError, match=r"needs sequences \['09', '10'\], which are absent"):
        resolve_split("paper-b", ["00", "02", "03", "04", "05", "06", "07", "08"])
    with pytest.raises(ValueError, match="unknown split 'paper-c'; expected one of"):
        resolve_split("paper-c", ["00"])
    with pytest.raises(ValueError, match="needs at least 4 sequences"):
        resolve_split("synth", ["00", "01", "02"])


def test_synth_split_follows_the_sequences_present():
    eight = [f"{i:02d}" for i in range(8)]
    assert resolve_split("synth", reversed(eight)) == SPLITS["synth"]
    assert resolve_split("synth", ["00", "01", "02", "03", "04"]) == {"train": ["00", "01"], "val": ["02"],
                                                                      "test": ["03", "04"]}
