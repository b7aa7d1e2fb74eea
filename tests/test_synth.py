"""The built-in synthetic driving data set: determinism, KITTI layout and formats, pose convention, real
trajectories, and that appearance does not predict the distance while motion does."""

import numpy as np
import pytest
from PIL import Image

from distancenet.data import read_poses, window_distances
from distancenet.data import synth

SIZE = (40, 16)  # (W, H): tiny images keep the renders fast


def _render(root, **kwargs):
    args = dict(sequences=2, frames=12, size=SIZE, seed=3, progress=False, workers=1)
    args.update(kwargs)
    return synth.render_dataset(root, **args)


def _images(root, sequence):
    files = sorted((root / "sequences" / sequence / "image_2").glob("*.png"))
    return np.stack([np.asarray(Image.open(f)) for f in files])


def test_deterministic_for_a_seed_and_different_across_seeds(tmp_path):
    a, b = _render(tmp_path / "a"), _render(tmp_path / "b", workers=2)
    c = _render(tmp_path / "c", seed=4)
    for sequence in ("00", "01"):
        assert np.array_equal(_images(a, sequence), _images(b, sequence))
        assert (a / "poses" / f"{sequence}.txt").read_text() == (b / "poses" / f"{sequence}.txt").read_text()
        assert not np.array_equal(_images(a, sequence), _images(c, sequence))
    # the sequences of one data set differ from each other too (own trajectory and look)
    assert not np.array_equal(_images(a, "00"), _images(a, "01"))


def test_kitti_layout_and_formats(tmp_path):
    root = _render(tmp_path / "synth", sequences=2, frames=15)
    assert sorted(p.name for p in (root / "sequences").iterdir()) == ["00", "01"]
    assert sorted(p.name for p in (root / "poses").iterdir()) == ["00.txt", "01.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "staging folders were left behind"
    for sequence in ("00", "01"):
        folder = root / "sequences" / sequence
        names = sorted(p.name for p in (folder / "image_2").iterdir())
        assert names == [f"{i:06d}.png" for i in range(15)]
        image = Image.open(folder / "image_2" / names[0])
        assert image.mode == "RGB" and image.size == SIZE
        times = np.loadtxt(folder / "times.txt")
        np.testing.assert_allclose(np.diff(times), 1 / synth.FPS, rtol=1e-6)
        rows = [line.split() for line in (root / "poses" / f"{sequence}.txt").read_text().splitlines()]
        assert len(rows) == 15 and all(len(row) == 12 for row in rows)
        calib = dict(line.split(":", 1) for line in (folder / "calib.txt").read_text().splitlines())
        assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"]
        p2 = np.array(calib["P2"].split(), dtype=float).reshape(3, 4)
        focal, cx, cy = synth.camera_intrinsics(SIZE)
        np.testing.assert_allclose(p2[:, :3], [[focal, 0, cx], [0, focal, cy], [0, 0, 1]])
        assert np.array(calib["Tr"].split(), dtype=float).shape == (12,)


def test_rewriting_replaces_the_old_data_set(tmp_path):
    root = _render(tmp_path / "synth", sequences=2)
    _render(root, sequences=1, frames=10)
    assert sorted(p.name for p in (root / "sequences").iterdir()) == ["00"]
    assert len(list((root / "sequences" / "00" / "image_2").iterdir())) == 10
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synth"]


@pytest.mark.parametrize("kwargs, word", [(dict(size=(4, 16)), "size"), (dict(frames=5), "frames"),
                                          (dict(sequences=0), "sequences")])
def test_bad_arguments_name_themselves(tmp_path, kwargs, word):
    with pytest.raises(ValueError, match=word):
        _render(tmp_path / "synth", **kwargs)
    assert not tmp_path.exists() or not list(tmp_path.iterdir())


def test_pose_convention_and_speed_integral():
    trajectory = synth.simulate_trajectory(400, np.random.default_rng(0))
    poses = trajectory.poses
    np.testing.assert_allclose(poses[0], np.eye(4)[:3], atol=1e-12)  # camera 0 is frame 0
    rotations = poses[:, :, :3]
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rotations.shape),
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-9)
    # The camera drives forward (+z of its own frame), never sideways or backwards, and stays at its height.
    steps = np.diff(poses[:, :, 3], axis=0)
    local = np.einsum("nji,nj->ni", rotations[:-1], steps)
    moving = trajectory.step_distances > 0.05
    assert np.all(local[moving, 2] > 0.98 * trajectory.step_distances[moving])
    np.testing.assert_allclose(poses[:, 1, 3], 0.0, atol=1e-12)
    # Distance from the poses equals the simulated speed integral (chords of arcs: at most a hair shorter).
    np.testing.assert_allclose(np.linalg.norm(steps, axis=1), trajectory.step_distances, rtol=2e-3, atol=1e-6)
    integral = np.concatenate([[0.0], np.cumsum(trajectory.step_distances)])
    np.testing.assert_allclose(window_distances(poses, 10), integral[9:] - integral[:-9], rtol=2e-3, atol=1e-5)
    # the speeds integrate to the same distances (trapezoid rule of the frame-rate samples, loose)
    trapezoid = (trajectory.speeds[1:] + trajectory.speeds[:-1]) / 2 / synth.FPS
    assert abs(trapezoid.sum() - trajectory.step_distances.sum()) < 0.01 * trajectory.step_distances.sum() + 0.5


def test_speed_varies_strongly_within_every_sequence():
    for seed in range(6):
        trajectory = synth.simulate_trajectory(400, np.random.default_rng(seed))
        speeds = trajectory.speeds
        assert speeds.min() >= 0 and speeds.max() <= synth.MAX_SPEED + 1e-9
        assert speeds.min() < 1.0 and speeds.max() > 0.6 * synth.MAX_SPEED, (seed, speeds.min(), speeds.max())
        assert np.abs(np.diff(speeds)).max() * synth.FPS <= 3.5 + 1e-6  # m/s^2: vehicle-like accelerations


def test_written_poses_are_the_simulated_ones(tmp_path):
    root = _render(tmp_path / "synth", sequences=1, frames=20)
    written = read_poses(root / "poses" / "00.txt")
    child = np.random.SeedSequence(3).spawn(1)[0]
    expected = synth.simulate_trajectory(20, np.random.default_rng(child.spawn(2)[0])).poses
    np.testing.assert_allclose(written, expected, atol=1e-5)


def test_real_trajectory_is_driven(tmp_path, kitti_shared):
    source = kitti_shared / "poses" / "05.txt"
    root = synth.render_dataset(tmp_path / "real", frames=40, size=SIZE, poses=[source], progress=False, workers=1)
    written = read_poses(root / "poses" / "00.txt")
    original = read_poses(source)[:40]
    assert len(written) == 40 and len(list((root / "sequences" / "00" / "image_2").iterdir())) == 40
    # level camera on flat ground: the ground-plane distances are kept, height changes are dropped
    planar = np.linalg.norm(np.diff(original[:, :, 3][:, [0, 2]], axis=0), axis=1)
    np.testing.assert_allclose(np.linalg.norm(np.diff(written[:, :, 3], axis=0), axis=1), planar, atol=1e-4)
    np.testing.assert_allclose(written[:, 1, 3], 0.0, atol=1e-6)


def _window_statistics(root, sequences):
    """Per window: its distance, the first frame's brightness and texture energy, and a crude normal-flow
    magnitude of the ground (lower half): the sum over the 9 pairs of mean |I[t+1] - I[t]| / mean |dI/dy|."""
    distance, brightness, texture, motion = [], [], [], []
    for sequence in sequences:
        images = _images(root, sequence).astype(np.float64).mean(axis=-1)
        d = window_distances(read_poses(root / "poses" / f"{sequence}.txt"), 10)
        for start in range(0, len(d), 3):
            first = images[start]
            distance.append(d[start])
            brightness.append(first.mean())
            texture.append(np.abs(np.diff(first, axis=0)).mean() + np.abs(np.diff(first, axis=1)).mean())
            ground = images[start:start + 10, first.shape[0] // 2:]
            temporal = np.abs(np.diff(ground, axis=0)).mean(axis=(1, 2))
            spatial = np.abs(np.diff(ground[:-1], axis=1)).mean(axis=(1, 2)) + 1e-3
            motion.append((temporal / spatial).sum())
    return [np.asarray(v) for v in (distance, brightness, texture, motion)]


def _rank_correlation(a, b):
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def test_appearance_does_not_predict_distance_but_motion_does(tmp_path):
    root = synth.render_dataset(tmp_path / "synth", sequences=6, frames=80, size=(64, 24), seed=11,
                                progress=False, workers=2)
    distance, brightness, texture, motion = _window_statistics(root, [f"{i:02d}" for i in range(6)])
    assert distance.std() > 2.0  # the statistic below is about a wide range of distances
    assert abs(_rank_correlation(brightness, distance)) < 0.3
    assert abs(_rank_correlation(texture, distance)) < 0.3
    # The positive control: the same statistic sees the distance in the motion between frames.
    assert _rank_correlation(motion, distance) > 0.5


def test_command_line(tmp_path, capsys):
    synth.main(["--out", str(tmp_path / "cli"), "--sequences", "1", "--frames", "10", "--size", "24x12",
                "--seed", "1", "--workers", "1", "--quiet"])
    assert Image.open(tmp_path / "cli" / "sequences" / "00" / "image_2" / "000009.png").size == (24, 12)
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        synth.main(["--out", str(tmp_path / "bad"), "--size", "24by12"])
