"""The preprocessing cache: content, reuse, stale and corrupt caches refused, nothing half written."""

import json
import os
import pickle

import numpy as np
import pytest
from PIL import Image

from distancenet.data import DataError, open_cache, prepare_cache, read_poses, window_distances, write_cache
from distancenet.data import cache as cache_module
from distancenet.data import kitti
from test_kitti import write_kitti

SIZE = (20, 8)


def leftovers(folder):
    return sorted(path.name for path in folder.iterdir() if ".tmp-" in path.name or ".old-" in path.name)


@pytest.fixture
def root(tmp_path):
    return write_kitti(tmp_path / "kitti", {"00": 12, "03": 11, "11": 10}, poses=["00", "03"])


@pytest.fixture
def built(root, tmp_path):
    return prepare_cache(root, tmp_path / "cache", size=SIZE, progress=False)


def test_cache_holds_resized_frames_poses_and_distances(root, built, tmp_path):
    cache = open_cache(built)
    assert cache.sequences == ["00", "03", "11"] and cache.size == SIZE
    frames = cache.frames("03")
    assert frames.shape == (11, 3, 8, 20) and frames.dtype == np.uint8
    for i in (0, 10):
        np.testing.assert_array_equal(frames[i], kitti.load_frame(kitti.frame_paths(root, "03")[i], SIZE))
    poses = read_poses(root / "poses" / "03.txt")
    np.testing.assert_allclose(cache.poses("03"), poses)
    np.testing.assert_allclose(cache.distances("03"), window_distances(poses))
    assert cache.distances("03") == pytest.approx([18.0, 18.0])  # sequence index 1: 2 m a frame, 9 steps
    assert not cache.has_poses("11") and cache.distances("11") is None
    np.testing.assert_allclose(cache.times("00"), np.arange(12) * 0.1)
    index = json.loads((built / "index.json").read_text())
    assert index["sequences"]["03"]["distances"]["values"] == pytest.approx([18.0, 18.0])
    assert index["resample"] == kitti.RESAMPLE_NAME and index["sequences"]["00"]["source_size"] == [40, 12]
    assert leftovers(tmp_path) == []


def test_selected_sequences_only(root, tmp_path):
    cache = open_cache(prepare_cache(root, tmp_path / "c", size=SIZE, sequences=["03"], progress=False))
    assert cache.sequences == ["03"]
    with pytest.raises(DataError, match=r"sequences \['05'\] are not in"):
        prepare_cache(root, tmp_path / "d", size=SIZE, sequences=["03", "05"], progress=False)


def test_up_to_date_cache_is_reused(root, built):
    before = (built / "00.npy").stat().st_mtime_ns
    assert prepare_cache(root, built, size=SIZE, progress=False) == built
    assert (built / "00.npy").stat().st_mtime_ns == before


def touch_later(path):
    stat = path.stat()
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))


def test_stale_cache_is_refused_then_rebuilt(root, built, tmp_path):
    frame = root / "sequences" / "03" / "image_2" / "000004.png"
    Image.new("RGB", (40, 12), (255, 0, 0)).save(frame)
    touch_later(frame)
    with pytest.raises(DataError, match=r"stale.*changed: \['03'\]"):
        open_cache(built)
    with pytest.raises(DataError, match=r"stale.*--rebuild"):
        prepare_cache(root, built, size=SIZE, progress=False)
    prepare_cache(root, built, size=SIZE, progress=False, rebuild=True)
    np.testing.assert_array_equal(open_cache(built).frames("03")[4], np.array([255, 0, 0])[:, None, None]
                                  * np.ones((3, 8, 20), dtype=np.uint8))
    assert leftovers(tmp_path) == []


def test_changed_pose_file_or_size_is_stale(root, built):
    touch_later(root / "poses" / "00.txt")
    with pytest.raises(DataError, match=r"changed: \['00'\]"):
        open_cache(built)
    with pytest.raises(DataError, match="stale"):
        prepare_cache(root, built, size=(24, 8), progress=False)


def test_moved_cache_warns_that_it_cannot_be_checked(root, built, tmp_path):
    os.replace(root, tmp_path / "elsewhere")
    with pytest.warns(UserWarning, match="cannot be checked for staleness"):
        cache = open_cache(built)
    assert cache.num_frames("00") == 12


def test_truncated_array_is_refused(built):
    path = built / "03.npy"
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size - 100)
    with pytest.raises(DataError, match=r"03\.npy has \d+ bytes, the index records \d+ \(truncated"):
        open_cache(built)


def test_wrong_shape_or_dtype_is_refused(built):
    # Same byte count, transposed shape: only the shape check can tell.
    np.save(built / "03.npy", np.zeros((11, 3, 20, 8), dtype=np.uint8))
    with pytest.raises(DataError, match=r"03\.npy is uint8 \(11, 3, 20, 8\), expected uint8 \(11, 3, 8, 20\)"):
        open_cache(built, check_source=False)


def test_missing_files_and_bad_index_are_refused(built):
    (built / "11.npy").unlink()
    with pytest.raises(DataError, match=r"11\.npy of sequence 11 is missing"):
        open_cache(built)
    (built / "index.json").write_text('{"format": "distancenet-frame-cache", "version": 1, "si')
    with pytest.raises(DataError, match="index.json is not valid JSON"):
        open_cache(built)
    (built / "index.json").write_text('{"format": "distancenet-frame-cache", "version": 1}')
    with pytest.raises(DataError, match="lacks or garbles an entry"):
        open_cache(built)
    (built / "index.json").unlink()
    with pytest.raises(DataError, match="has no index.json: it is incomplete"):
        open_cache(built)


def test_corrupt_cache_is_refused_by_prepare_unless_rebuild(root, built):
    (built / "index.json").write_text("{")
    with pytest.raises(DataError, match="not valid JSON.*rebuild=True"):
        prepare_cache(root, built, size=SIZE, progress=False)
    prepare_cache(root, built, size=SIZE, progress=False, rebuild=True)
    assert open_cache(built).sequences == ["00", "03", "11"]


def test_interrupted_build_leaves_nothing(root, tmp_path, monkeypatch):
    calls = []
    real = kitti.load_frame

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 15:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(kitti, "load_frame", interrupted)
    with pytest.raises(KeyboardInterrupt):
        prepare_cache(root, tmp_path / "cache", size=SIZE, progress=False, workers=1)
    assert not (tmp_path / "cache").exists() and leftovers(tmp_path) == []


def test_interrupted_rebuild_keeps_the_old_cache(root, built, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(kitti, "load_frame", broken)
    with pytest.raises(KeyboardInterrupt):
        prepare_cache(root, built, size=SIZE, progress=False, rebuild=True)
    assert open_cache(built).sequences == ["00", "03", "11"] and leftovers(tmp_path) == []


def test_bad_input_leaves_no_cache(root, tmp_path):
    Image.new("L", (40, 12)).save(root / "sequences" / "03" / "image_2" / "000005.png")
    with pytest.raises(DataError, match=r"03.image_2.000005\.png: expected an 8-bit RGB image"):
        prepare_cache(root, tmp_path / "cache", size=SIZE, progress=False)
    assert not (tmp_path / "cache").exists() and leftovers(tmp_path) == []
    Image.new("RGB", (40, 12)).save(root / "sequences" / "03" / "image_2" / "000005.png")
    lines = (root / "poses" / "00.txt").read_text().splitlines()
    lines[6] = "1 2 3"
    (root / "poses" / "00.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"00\.txt, line 7: expected 12 numbers"):
        prepare_cache(root, tmp_path / "cache", size=SIZE, progress=False)
    assert not (tmp_path / "cache").exists() and leftovers(tmp_path) == []


def test_rebuild_never_deletes_a_folder_that_is_not_a_cache(root, tmp_path):
    out = tmp_path / "precious"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    with pytest.raises(DataError, match="holds files a cache does not"):
        prepare_cache(root, out, size=SIZE, progress=False, rebuild=True)
    assert (out / "thesis.tex").read_text() == "years of work" and leftovers(tmp_path) == []


def test_bad_size(root, tmp_path):
    with pytest.raises(DataError, match=r"size must be \(W, H\)"):
        prepare_cache(root, tmp_path / "c", size=(768,), progress=False)


def test_write_cache_round_trip_and_pickle_is_small(tmp_path):
    frames = {"00": np.random.default_rng(0).integers(0, 256, (30, 3, 16, 48), dtype=np.uint8)}
    poses = {"00": np.tile(np.eye(3, 4), (30, 1, 1))}
    poses["00"][:, 0, 3] = np.arange(30) * 0.5
    cache = open_cache(write_cache(tmp_path / "c", frames, poses))
    np.testing.assert_array_equal(cache.frames("00"), frames["00"])
    assert cache.size == (48, 16) and cache.distances("00") == pytest.approx(np.full(21, 4.5))
    with pytest.raises(DataError, match="exists; pass rebuild=True"):
        write_cache(tmp_path / "c", frames)
    cache.frames("00")
    # Workers under spawn get the index only, and map the file themselves.
    assert len(pickle.dumps(cache)) < frames["00"].nbytes / 10
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(cache)).frames("00")[3], frames["00"][3])


def test_cache_frames_are_copy_on_write(built):
    cache = open_cache(built)
    frames = cache.frames("00")
    original = frames[0].copy()
    frames[0] = 0  # a careless in-place edit downstream must not reach the file
    np.testing.assert_array_equal(open_cache(built).frames("00")[0], original)
    assert cache_module.INDEX_NAME == "index.json"
