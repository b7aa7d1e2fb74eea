"""The built-in synthetic driving data set: KITTI-layout sequences rendered by vectorised numpy ray casting.

A pinhole camera CAMERA_HEIGHT metres above a flat textured ground drives at 10 frames per second along a
vehicle-like trajectory (or a given real one). The scene is a road that follows the trajectory (asphalt noise at
several scales, dashed lane markings, curbs, pavement or grass) lined with buildings, parked cars and poles that give
parallax, under a sky. As on KITTI, the distance traveled is recoverable only from how the ground moves between
frames seen from a known height: appearance (textures, colours, lighting, marking spacing, scene density) is drawn
from a random stream independent of the one that draws the speed profile, and the speed varies strongly inside
every sequence (accelerations, stops), so no single image tells the speed.

Geometry. The camera is kept level (yaw only), so every image column is a vertical plane through the camera:
a ray's horizontal direction depends on its column only and its slope on its row only. Ground hits are then a
function of the row, and the walls of the objects (vertical prisms standing on the ground) are intersected per
column in 2-D; per pixel only depth comparisons remain. Textures are procedural and prefiltered by clamping
frequencies that a pixel's ground footprint cannot resolve, and each image is supersampled SUPERSAMPLE x and box
filtered, so that small images are not dominated by aliasing.

Layout (as KITTI odometry): ROOT/sequences/XX/image_2/NNNNNN.png, ROOT/sequences/XX/times.txt,
ROOT/sequences/XX/calib.txt, ROOT/poses/XX.txt with the 3x4 [R|t] of camera i in camera frame 0 (x right, y down,
z forward, metres).
"""

import argparse
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from .cache import swap_in_directory

FPS = 10.0
CAMERA_HEIGHT = 1.65  # metres above the ground, as KITTI's colour cameras
MAX_SPEED = 14.0  # m/s: the top of the simulated speed profiles
FOCAL_PER_WIDTH = 0.6  # focal length / image width: KITTI's is 718 / 1241 = 0.58
HORIZON_PER_HEIGHT = 0.25  # principal point row / image height: the ground fills the lower three quarters
SUPERSAMPLE = 2
MAX_LAYERS = 12  # the nearest object walls each image column is tested against
VIEW_DISTANCE = 120.0  # metres: objects beyond are not drawn (they cover less than a pixel's parallax)


# ---------------------------------------------------------------------------------------------- trajectories


def _heading_rotation(yaw):
    """Camera-to-world rotation for a level camera with heading yaw (radians; positive turns towards +x, right)."""
    c, s = np.cos(yaw), np.sin(yaw)
    zero, one = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, zero, s], -1), np.stack([zero, one, zero], -1),
                     np.stack([-s, zero, c], -1)], -2)


def planar_poses(x, z, yaw) -> np.ndarray:
    """(N, 3, 4) KITTI poses [R|t] of a level camera at ground-plane positions (x, z) with headings yaw."""
    poses = np.zeros((len(x), 3, 4))
    poses[:, :, :3] = _heading_rotation(np.asarray(yaw, dtype=np.float64))
    poses[:, 0, 3], poses[:, 2, 3] = x, z
    return poses


@dataclass
class Trajectory:
    poses: np.ndarray  # (N, 3, 4) camera i in camera frame 0
    speeds: np.ndarray  # (N,) m/s at each frame (NaN for real trajectories)
    step_distances: np.ndarray  # (N-1,) metres driven between consecutive frames (the speed integral)


def simulate_trajectory(frames: int, rng: np.random.Generator, substeps: int = 20) -> Trajectory:
    """A vehicle-like drive: speed segments towards targets in [0, MAX_SPEED] m/s with random accelerations, stops
    held for 1-4 s, and turns of random curvature; integrated with `substeps` Euler steps per frame.

    The targets are stratified over the speed range and shuffled, so that every sequence spans slow and fast
    driving (a sequence's mean speed says little about any window's)."""
    dt = 1.0 / FPS / substeps
    n = frames * substeps
    n_segments = max(2, int(np.ceil(frames / FPS / 5.0)))  # a new target every ~5 s
    strata = (np.arange(n_segments) + rng.uniform(size=n_segments)) / n_segments
    targets = rng.permutation(strata * MAX_SPEED)
    targets[targets < 0.12 * MAX_SPEED] = 0.0  # the lowest stratum is a stop
    durations = rng.uniform(3.0, 7.0, n_segments)
    bounds = np.minimum((np.cumsum(durations) / durations.sum() * n).astype(int), n)
    accels = rng.uniform(1.0, 3.5, n_segments)  # m/s^2, both ways

    speed = np.empty(n + 1)
    v = rng.uniform(0.0, MAX_SPEED)
    segment = 0
    for i in range(n + 1):
        while segment < n_segments - 1 and i >= bounds[segment]:
            segment += 1
        step = accels[segment] * dt
        v = min(v + step, targets[segment]) if v < targets[segment] else max(v - step, targets[segment])
        speed[i] = v

    # Curvature: straight stretches and turns (radius >= 15 m), switched every 2-8 s, slewed smoothly.
    curvature_target = np.zeros(n + 1)
    i = 0
    while i <= n:
        length = int(rng.uniform(2.0, 8.0) * FPS * substeps)
        if rng.uniform() < 0.4:
            curvature_target[i:i + length] = rng.choice([-1, 1]) * rng.uniform(1 / 200, 1 / 15)
        i += length
    kernel = np.ones(int(FPS * substeps)) / int(FPS * substeps)  # 1 s ramps in and out of a turn
    curvature = np.convolve(np.pad(curvature_target, len(kernel), mode="edge"), kernel, mode="same")
    curvature = curvature[len(kernel):len(kernel) + n + 1]

    yaw = np.concatenate([[0.0], np.cumsum(speed[:-1] * curvature[:-1] * dt)])
    x = np.concatenate([[0.0], np.cumsum(speed[:-1] * np.sin(yaw[:-1]) * dt)])
    z = np.concatenate([[0.0], np.cumsum(speed[:-1] * np.cos(yaw[:-1]) * dt)])
    travelled = np.concatenate([[0.0], np.cumsum(speed[:-1] * dt)])
    frame = slice(0, n, substeps)
    return Trajectory(planar_poses(x[frame], z[frame], yaw[frame]), speed[frame],
                      np.diff(travelled[frame]))


def _read_pose_file(path) -> np.ndarray:
    try:
        from . import read_poses
    except ImportError:  # the KITTI reader is not there: plain 12-number lines
        read_poses = None
    if read_poses is not None:
        return read_poses(path)
    return np.loadtxt(path, dtype=np.float64).reshape(-1, 3, 4)


def trajectory_from_poses(poses: np.ndarray) -> Trajectory:
    """The level-camera version of a real trajectory: ground position (x, z) and heading of each camera; height,
    pitch and roll are dropped (the ground is flat here), so the written poses are the rendered ones. Frames
    without a pose (NaN) are filled by linear interpolation."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (3, 4):
        raise ValueError(f"synth: poses must be (N, 3, 4), got {poses.shape}")
    frame_index = np.arange(len(poses))
    valid = np.isfinite(poses).all(axis=(1, 2))
    if valid.sum() < 2:
        raise ValueError("synth: a pose file needs at least two valid poses")
    x = np.interp(frame_index, frame_index[valid], poses[valid, 0, 3])
    z = np.interp(frame_index, frame_index[valid], poses[valid, 2, 3])
    yaw = np.unwrap(np.arctan2(poses[:, 0, 2], poses[:, 2, 2])[valid])
    yaw = np.interp(frame_index, frame_index[valid], yaw)
    # Re-express in the first camera's frame, which is level by construction.
    c, s = np.cos(-yaw[0]), np.sin(-yaw[0])
    dx, dz = x - x[0], z - z[0]
    x, z = c * dx + s * dz, -s * dx + c * dz
    planar = planar_poses(x, z, yaw - yaw[0])
    steps = np.hypot(np.diff(x), np.diff(z))
    return Trajectory(planar, np.full(len(x), np.nan), steps)


# ---------------------------------------------------------------------------------------------- scene


def _noise_tile(rng: np.random.Generator, n: int = 256) -> np.ndarray:
    """Periodic band-limited noise (n x n, zero mean, unit std): white noise low-passed in Fourier space."""
    spectrum = np.fft.fft2(rng.standard_normal((n, n)))
    f = np.fft.fftfreq(n)
    radius = np.hypot(f[:, None], f[None, :])
    tile = np.real(np.fft.ifft2(spectrum * np.exp(-(radius / 0.12) ** 2)))
    return ((tile - tile.mean()) / tile.std()).astype(np.float32)


def _sample_tile(tile, u, v):
    """Bilinear, wrapping lookup of tile at texel coordinates (u, v)."""
    n = tile.shape[0]
    u0, v0 = np.floor(u), np.floor(v)
    fu, fv = (u - u0).astype(np.float32), (v - v0).astype(np.float32)
    u0, v0 = u0.astype(np.int64) & (n - 1), v0.astype(np.int64) & (n - 1)
    u1, v1 = (u0 + 1) & (n - 1), (v0 + 1) & (n - 1)
    top = tile[v0, u0] * (1 - fu) + tile[v0, u1] * fu
    bottom = tile[v1, u0] * (1 - fu) + tile[v1, u1] * fu
    return top * (1 - fv) + bottom * fv


def _fractal_noise(tile, a, b, footprint, finest, octaves, offsets, gain=0.6):
    """Sum of octaves of the tile at texel sizes finest * 2^k metres, each faded out where the pixel footprint
    (metres) exceeds its texel size: the frequency clamping that keeps far ground from aliasing."""
    total = np.zeros(np.shape(a), np.float32)
    amplitude, norm = 1.0, 0.0
    for k in range(octaves):
        texel = finest * 2 ** k
        weight = np.clip(2.0 - footprint / texel, 0.0, 1.0)
        if weight.any():
            ou, ov = offsets[k]
            total += amplitude * weight * _sample_tile(tile, a / texel + ou, b / texel + ov)
        norm += amplitude ** 2
        amplitude *= gain
    return total / np.sqrt(norm)


def _band(distance, half_width, footprint):
    """Coverage in [0, 1] of a band |distance| < half_width by a pixel of the given footprint (box-filtered)."""
    return np.clip((half_width - np.abs(distance)) / np.maximum(footprint, 1e-3) + 0.5, 0.0, 1.0)


@dataclass
class Scene:
    """Everything one sequence looks like, drawn from its appearance stream only."""
    tile: np.ndarray
    offsets: np.ndarray  # (16, 2) texel offsets decorrelating octaves and materials
    road_path: np.ndarray  # (M, 2) road centre polyline (x, z), 2 m vertices
    road_s: np.ndarray  # (M,) arc length at each vertex
    camera_s0: float  # arc length of the first camera (the straight extension behind it)
    half_width: float
    lane_width: float
    dash_length: float
    dash_period: float
    edge_lines: bool
    asphalt: np.ndarray  # RGB
    asphalt_contrast: float
    verge: np.ndarray
    verge_contrast: float
    curb: np.ndarray
    marking: np.ndarray
    sky_top: np.ndarray
    sky_horizon: np.ndarray
    sun_azimuth: float
    sun: float
    ambient: float
    boxes: np.ndarray  # (K, 6): centre x, z, yaw, half length, half depth, height
    box_kind: np.ndarray  # (K,) 0 building, 1 car, 2 pole
    box_colour: np.ndarray  # (K, 3)
    box_pattern: np.ndarray  # (K, 3): window period along, window period up, window fraction


PATH_EXTENSION = 150.0  # metres of straight road before the first and after the last camera


def _resample_path(points, spacing=2.0, extension=PATH_EXTENSION):
    """A polyline through the trajectory at `spacing` metres, extended straight before the start and after the end
    so that there is road behind the first camera and ahead of the last one."""
    steps = np.hypot(*np.diff(points, axis=0).T)
    keep = np.concatenate([[True], steps > 1e-6])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    if s[-1] < spacing:  # a vehicle that never moves: a straight road along its heading
        points, s = np.array([points[0], points[0] + [0.0, spacing]]), np.array([0.0, spacing])
    samples = np.arange(0.0, s[-1] + 1e-9, spacing)
    path = np.stack([np.interp(samples, s, points[:, 0]), np.interp(samples, s, points[:, 1])], -1)
    if len(path) < 2:
        path = np.stack([points[0], points[-1]])
    head, tail = path[1] - path[0], path[-1] - path[-2]
    head, tail = head / np.linalg.norm(head), tail / np.linalg.norm(tail)
    ext = np.arange(spacing, extension + 1e-9, spacing)[:, None]
    path = np.concatenate([path[0] - ext[::-1] * head, path, path[-1] + ext * tail])
    return path, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])


def _distance_to_path(points, path):
    """(P,) distance from each (x, z) point to the polyline."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(((points[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    closest = a + t[..., None] * ab
    return np.hypot(*(points[:, None] - closest).transpose(2, 0, 1)).min(axis=1)


def _place_objects(rng, path, s, half_width):
    """Buildings, parked cars and poles along both sides of the road, oriented with it; any whose footprint comes
    within a metre of the road surface anywhere (inside of turns, crossings) is dropped."""
    density = rng.uniform(0.3, 1.0)  # suburban to urban, per sequence
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    normals = np.stack([tangents[:, 1], -tangents[:, 0]], -1)  # right of the direction of travel
    rows = []
    for side in (-1.0, 1.0):
        for kind, gap, setback, length, depth, height in (
                (0, (6.0, 30.0), (2.5, 10.0), (4.0, 14.0), (4.0, 10.0), (4.0, 18.0)),
                (1, (6.0, 40.0), (0.6, 1.0), (1.9, 2.3), (0.85, 0.95), (1.3, 1.6)),
                (2, (8.0, 35.0), (0.3, 0.8), (0.06, 0.12), (0.06, 0.12), (3.0, 7.0))):
            position = rng.uniform(0, gap[1])
            while position < s[-1]:
                i = min(np.searchsorted(s, position), len(s) - 1)
                hl, hd, h = rng.uniform(*length), rng.uniform(*depth), rng.uniform(*height)
                offset = half_width + rng.uniform(*setback) + hd
                centre = path[i] + side * offset * normals[i]
                yaw = np.arctan2(tangents[i, 0], tangents[i, 1])
                rows.append((centre[0], centre[1], yaw, hl, hd, h, kind))
                position += 2 * hl + rng.uniform(*gap) / density
    boxes = np.array(rows, dtype=np.float64)
    c, sn = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    corners = []
    for ca, cb in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        along, across = ca * boxes[:, 3], cb * boxes[:, 4]
        # local z (along the road) maps to (sin, cos), local x (across) to (cos, -sin)
        corners.append(np.stack([boxes[:, 0] + along * sn + across * c, boxes[:, 1] + along * c - across * sn], -1))
    clearance = np.min([_distance_to_path(p, path) for p in corners], axis=0)
    return boxes[clearance > half_width + 0.3]


def make_scene(rng: np.random.Generator, trajectory: Trajectory) -> Scene:
    positions = trajectory.poses[:, [0, 2], 3]
    half_width = rng.uniform(3.5, 7.5)
    lane_width = rng.uniform(2.8, 3.8)
    # The camera drives in a right-hand lane: the road centre is half a lane to its left.
    path, s = _resample_path(positions)
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    road_path = path - 0.5 * lane_width * np.stack([tangents[:, 1], -tangents[:, 0]], -1)
    boxes = _place_objects(rng, road_path, s, half_width)
    kind = boxes[:, 6].astype(int)
    colour = rng.uniform(0.25, 0.9, (len(boxes), 3)) * rng.uniform(0.6, 1.0, (len(boxes), 1))
    colour[kind == 2] = rng.uniform(0.3, 0.6, (np.sum(kind == 2), 1))  # grey poles
    pattern = np.stack([rng.uniform(1.2, 3.5, len(boxes)), rng.uniform(2.5, 3.5, len(boxes)),
                        rng.uniform(0.3, 0.6, len(boxes))], -1)
    grass = rng.uniform() < 0.5
    verge = rng.uniform([0.15, 0.3, 0.1], [0.35, 0.55, 0.25]) if grass else rng.uniform(0.45, 0.7) * np.ones(3)
    tint = rng.uniform(0.9, 1.1, 3)
    dash_length = rng.uniform(1.5, 4.0)
    return Scene(
        tile=_noise_tile(rng), offsets=rng.uniform(0, 256, (16, 2)), road_path=road_path, road_s=s,
        camera_s0=PATH_EXTENSION,
        half_width=half_width, lane_width=lane_width, dash_length=dash_length,
        dash_period=dash_length + rng.uniform(2.0, 10.0), edge_lines=bool(rng.uniform() < 0.6),
        asphalt=rng.uniform(0.22, 0.45) * tint, asphalt_contrast=rng.uniform(0.2, 0.45),
        verge=verge * tint, verge_contrast=rng.uniform(0.15, 0.35), curb=rng.uniform(0.55, 0.8) * tint,
        marking=rng.uniform(0.75, 0.95) * np.array([1.0, 1.0, rng.uniform(0.7, 1.0)]),
        sky_top=rng.uniform([0.25, 0.4, 0.65], [0.5, 0.6, 0.9]), sky_horizon=rng.uniform(0.7, 0.95, 3),
        sun_azimuth=rng.uniform(0, 2 * np.pi), sun=rng.uniform(0.3, 0.8), ambient=rng.uniform(0.5, 0.8),
        boxes=boxes[:, :6], box_kind=kind, box_colour=colour, box_pattern=pattern)


# ---------------------------------------------------------------------------------------------- rendering


def camera_intrinsics(size):
    """(focal, cx, cy) in pixels for an image of size (W, H)."""
    width, height = size
    return FOCAL_PER_WIDTH * width, width / 2.0, HORIZON_PER_HEIGHT * height


def _road_coordinates(scene, gx, gz, s_camera):
    """Arc length along the road and signed offset from its centre (positive right) of ground points.

    Only the road from 20 m behind to VIEW_DISTANCE ahead of the camera is searched (a trajectory may cross
    itself), coarse to fine: the nearest of every COARSE-th vertex, then the nearest vertex around it, then the
    projection onto the better of its two segments. This is the renderer's most expensive step."""
    coarse = 4
    first = max(np.searchsorted(scene.road_s, s_camera - 20.0) - 1, 0)
    last = min(np.searchsorted(scene.road_s, s_camera + VIEW_DISTANCE + 20.0) + 1, len(scene.road_s))
    path = scene.road_path[first:last].astype(np.float32)
    s = scene.road_s[first:last]
    px, pz = gx.astype(np.float32), gz.astype(np.float32)
    hub = np.arange(0, len(path), coarse)

    def nearest(candidates):  # candidates: (P, n) vertex indices or (n,) shared by all points
        dx, dz = px[:, None] - path[candidates, 0], pz[:, None] - path[candidates, 1]
        return np.argmin(dx * dx + dz * dz, axis=1)

    centre = hub[nearest(hub)]
    candidates = np.clip(centre[:, None] + np.arange(-coarse, coarse + 1), 0, len(path) - 1)
    vertex = np.take_along_axis(candidates, nearest(candidates)[:, None], 1)[:, 0]
    points = np.stack([px, pz], -1)
    best_along, best_lateral, best_d2 = None, None, None
    for a_index in (np.maximum(vertex - 1, 0), np.minimum(vertex, len(path) - 2)):
        a, b = path[a_index], path[a_index + 1]
        ab = b - a
        length = np.hypot(ab[:, 0], ab[:, 1])
        ap = points - a
        t = np.clip((ap[:, 0] * ab[:, 0] + ap[:, 1] * ab[:, 1]) / length ** 2, 0.0, 1.0)
        gap_x, gap_z = ap[:, 0] - t * ab[:, 0], ap[:, 1] - t * ab[:, 1]
        dist2 = gap_x * gap_x + gap_z * gap_z
        along = s[a_index] + t * length
        lateral = (ap[:, 0] * ab[:, 1] - ap[:, 1] * ab[:, 0]) / length
        if best_d2 is None:
            best_along, best_lateral, best_d2 = along, lateral, dist2
        else:
            closer = dist2 < best_d2
            best_along = np.where(closer, along, best_along)
            best_lateral = np.where(closer, lateral, best_lateral)
            best_d2 = np.where(closer, dist2, best_d2)
    return best_along, best_lateral


def _shade_ground(scene, gx, gz, footprint, s_camera):
    along, lateral = _road_coordinates(scene, gx, gz, s_camera)
    off = scene.offsets
    asphalt = _fractal_noise(scene.tile, gx, gz, footprint, 0.02, 7, off[0:7])
    verge = _fractal_noise(scene.tile, gx, gz, footprint, 0.04, 6, off[7:13])
    road = _band(lateral, scene.half_width, footprint)
    curb = _band(np.abs(lateral) - scene.half_width - 0.15, 0.15, footprint)
    colour = (road[..., None] * scene.asphalt * (1 + scene.asphalt_contrast * asphalt[..., None])
              + (1 - road)[..., None] * scene.verge * (1 + scene.verge_contrast * verge[..., None]))
    colour = colour * (1 - curb[..., None]) + curb[..., None] * scene.curb
    # Lane lines every lane width from the centre, dashed; solid edge lines on some roads.
    marking = np.zeros_like(lateral)
    phase = np.mod(along, scene.dash_period)
    dash = _band(phase - scene.dash_length / 2, scene.dash_length / 2, footprint)
    n_lanes = int(scene.half_width // scene.lane_width)
    for k in range(-n_lanes, n_lanes + 1):
        if abs(k * scene.lane_width) < scene.half_width - 0.5:
            marking = np.maximum(marking, dash * _band(lateral - k * scene.lane_width, 0.06, footprint))
    if scene.edge_lines:
        marking = np.maximum(marking, _band(np.abs(lateral) - scene.half_width + 0.3, 0.08, footprint))
    colour = colour * (1 - marking[..., None]) + marking[..., None] * scene.marking
    return colour * (scene.ambient + scene.sun * 0.6)


def render_frame(scene: Scene, pose: np.ndarray, size, s_camera: float) -> np.ndarray:
    """One (H, W, 3) uint8 image from the level camera with the given pose (3x4, in the world = frame 0)."""
    width, height = size
    focal, cx, cy = camera_intrinsics(size)
    ss = SUPERSAMPLE
    cols = (np.arange(width * ss) + 0.5) / ss - cx  # pixel-centre offsets from the principal point
    rows = (np.arange(height * ss) + 0.5) / ss - cy
    cam = pose[[0, 2], 3]
    yaw = np.arctan2(pose[0, 2], pose[2, 2])
    c, s = np.cos(yaw), np.sin(yaw)
    # Horizontal ray direction per column for lambda = camera depth (z = 1 in the camera frame).
    hx, hz = c * cols / focal + s, -s * cols / focal + c
    slope = rows / focal  # downward y per unit camera depth
    ray_length = np.sqrt(1 + (cols / focal)[None, :] ** 2 + slope[:, None] ** 2)

    depth = np.full((height * ss, width * ss), np.inf)
    colour = np.zeros((height * ss, width * ss, 3))

    # Ground: y = CAMERA_HEIGHT, hit at depth h / slope for rows below the horizon.
    below = slope > 1e-6
    ground_depth = np.where(below, CAMERA_HEIGHT / np.maximum(slope, 1e-6), np.inf)[:, None]
    ground_depth = np.minimum(np.broadcast_to(ground_depth, depth.shape), 1e4)
    cos_incidence = (slope[:, None] / ray_length).clip(1e-3)
    footprint = ground_depth * ray_length / focal / np.sqrt(cos_incidence)
    visible = np.broadcast_to(below[:, None], depth.shape)
    gx, gz = cam[0] + ground_depth * hx, cam[1] + ground_depth * hz
    colour[visible] = _shade_ground(scene, gx[visible], gz[visible], footprint[visible], s_camera)
    depth[visible] = ground_depth[visible]

    # Objects: each column's 2-D ray against each nearby box's footprint (slab test in the box frame).
    boxes = scene.boxes
    near = np.hypot(boxes[:, 0] - cam[0], boxes[:, 1] - cam[1]) < VIEW_DISTANCE
    boxes, kinds = boxes[near], scene.box_kind[near]
    colours, patterns = scene.box_colour[near], scene.box_pattern[near]
    if len(boxes):
        bc, bs = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
        ox, oz = cam[0] - boxes[:, 0], cam[1] - boxes[:, 1]
        # box frame: a = across (local x), b = along (local z)
        oa, ob = ox * bc - oz * bs, ox * bs + oz * bc
        da = hx[:, None] * bc - hz[:, None] * bs
        db = hx[:, None] * bs + hz[:, None] * bc
        with np.errstate(divide="ignore", invalid="ignore"):
            ta1, ta2 = (-boxes[:, 4] - oa) / da, (boxes[:, 4] - oa) / da
            tb1, tb2 = (-boxes[:, 3] - ob) / db, (boxes[:, 3] - ob) / db
        ta_in, ta_out = np.minimum(ta1, ta2), np.maximum(ta1, ta2)
        tb_in, tb_out = np.minimum(tb1, tb2), np.maximum(tb1, tb2)
        ta_in, ta_out = np.nan_to_num(ta_in, nan=-np.inf), np.nan_to_num(ta_out, nan=np.inf)
        tb_in, tb_out = np.nan_to_num(tb_in, nan=-np.inf), np.nan_to_num(tb_out, nan=np.inf)
        t_in, t_out = np.maximum(ta_in, tb_in), np.minimum(ta_out, tb_out)
        hit = (t_out > t_in) & (t_in > 0.05)
        t_in = np.where(hit, t_in, np.inf)
        order = np.argsort(t_in, axis=1)[:, :MAX_LAYERS]  # nearest walls first, per column
        column = np.arange(len(cols))[:, None]
        for layer in range(order.shape[1]):
            k = order[:, layer]
            t = t_in[column[:, 0], k]
            if not np.isfinite(t).any():
                break
            across_face = ta_in[column[:, 0], k] >= tb_in[column[:, 0], k]
            # coordinate along the wall that was entered, and the wall's orientation
            a_hit, b_hit = oa[k] + t * da[column[:, 0], k], ob[k] + t * db[column[:, 0], k]
            u_wall = np.where(across_face, b_hit, a_hit)
            normal_yaw = boxes[k, 2] + np.where(across_face, np.pi / 2, 0.0)
            light = scene.ambient + scene.sun * np.abs(np.cos(normal_yaw - scene.sun_azimuth))
            y = slope[:, None] * t[None, :]  # downward, from the camera
            height_above = CAMERA_HEIGHT - y
            wall = (height_above >= 0) & (height_above <= boxes[k, 5][None, :]) & (t[None, :] < depth)
            if not wall.any():
                continue
            rr, cc = np.nonzero(wall)
            kk = k[cc]
            fp = t[cc] * ray_length[rr, cc] / focal
            noise = _fractal_noise(scene.tile, u_wall[cc] + 37.0 * kk, height_above[rr, cc], fp, 0.03, 6,
                                   scene.offsets[10:16])
            base = colours[kk] * (1 + 0.2 * noise[:, None])
            period_u, period_v, fraction = patterns[kk, 0], patterns[kk, 1], patterns[kk, 2]
            is_building, is_car = kinds[kk] == 0, kinds[kk] == 1
            wu = _band(np.mod(u_wall[cc], period_u) - period_u / 2, fraction * period_u / 2, fp)
            wv = _band(np.mod(height_above[rr, cc], period_v) - period_v / 2, 0.3 * period_v, fp)
            window = wu * wv * is_building * (height_above[rr, cc] > 1.0)
            window = np.maximum(window, is_car * _band(height_above[rr, cc] - 1.15, 0.2, fp))
            base = base * (1 - window[:, None]) + window[:, None] * np.array([0.12, 0.14, 0.18])
            colour[rr, cc] = base * light[cc, None]
            depth[rr, cc] = t[cc]

    # Sky where nothing was hit: a vertical gradient (at infinity, so it moves only with rotation).
    sky = ~np.isfinite(depth)
    if sky.any():
        elevation = np.clip(-slope / 0.6, 0, 1)[:, None, None]
        sky_colour = scene.sky_horizon * (1 - elevation) + scene.sky_top * elevation
        colour = np.where(sky[..., None], np.broadcast_to(sky_colour, colour.shape), colour)

    image = colour.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


# ---------------------------------------------------------------------------------------------- writing


def _format_poses(poses):
    return "".join(" ".join(f"{v:.6e}" for v in pose.reshape(-1)) + "\n" for pose in poses)


def _calib_text(size):
    focal, cx, cy = camera_intrinsics(size)
    lines = []
    # KITTI's stereo rig: cameras 1 and 3 sit 0.54 m right of 0 and 2. Only image_2 is rendered (as camera 0 here).
    for name, baseline in (("P0", 0.0), ("P1", 0.54), ("P2", 0.0), ("P3", 0.54)):
        p = [focal, 0, cx, -focal * baseline, 0, focal, cy, 0, 0, 0, 1, 0]
        lines.append(f"{name}: " + " ".join(f"{v:.12e}" for v in p))
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.eye(4)[:3].reshape(-1)))
    return "\n".join(lines) + "\n"


def render_sequence(directory: Path, trajectory: Trajectory, scene: Scene, size, progress=None):
    """Write image_2/, times.txt and calib.txt of one sequence into directory."""
    images = directory / "image_2"
    images.mkdir(parents=True)
    arc = np.concatenate([[0.0], np.cumsum(trajectory.step_distances)])
    # The camera's arc length along the road, which picks the road segments near it (a trajectory may cross itself).
    for i, pose in enumerate(trajectory.poses):
        Image.fromarray(render_frame(scene, pose, size, scene.camera_s0 + arc[i])).save(
            images / f"{i:06d}.png", compress_level=1)
        if progress:
            progress(i)
    (directory / "times.txt").write_text("".join(f"{i / FPS:.6e}\n" for i in range(len(trajectory.poses))))
    (directory / "calib.txt").write_text(_calib_text(size))


def _render_one(job):
    """Render sequence `index` (its trajectory and scene from its own seed streams) into staging; returns its name."""
    staging, index, child, source, frames, size, progress = job
    motion_seed, look_seed = child.spawn(2)  # motion and look: independent, so appearance cannot predict speed
    if source is not None:
        trajectory = trajectory_from_poses(source[:frames] if frames else source)
    else:
        trajectory = simulate_trajectory(frames, np.random.default_rng(motion_seed))
    scene = make_scene(np.random.default_rng(look_seed), trajectory)
    name = f"{index:02d}"
    total = len(trajectory.poses)

    def report(i):
        if progress and ((i + 1) % 100 == 0 or i + 1 == total):
            print(f"synth: sequence {name} frame {i + 1}/{total}", flush=True)

    render_sequence(staging / "sequences" / name, trajectory, scene, size, report)
    (staging / "poses" / f"{name}.txt").write_text(_format_poses(trajectory.poses))
    return name


def render_dataset(out_root, sequences: int = 8, frames: int = 400, size=(128, 48), seed: int = 0, poses=None,
                   progress: bool = True, workers: int = None) -> Path:
    """Render the synthetic data set in KITTI odometry layout into out_root (written to a temporary folder beside
    it and renamed into place, so an interrupted run leaves nothing half written; an existing out_root is
    replaced). Returns out_root.

    sequences: how many simulated trajectories (ignored when `poses` is given). frames: frames per sequence
    (real trajectories are cut to their first `frames`; 0 keeps them whole). size: (W, H) pixels. seed: the
    whole data set is a function of it (not of `workers`). poses: pose files (KITTI 12-number format) whose
    trajectories are driven instead of simulated ones, one sequence each. workers: processes rendering
    sequences in parallel (default: min(sequences, CPUs))."""
    width, height = (int(v) for v in size)
    if width < 8 or height < 8:
        raise ValueError(f"synth: size must be (W, H) with both >= 8, got {tuple(size)}")
    if poses is None and sequences < 1:
        raise ValueError(f"synth: sequences must be >= 1, got {sequences}")
    if frames < 0 or (poses is None and frames < 10):
        raise ValueError(f"synth: frames must be >= 10 (a window), got {frames}")
    out_root = Path(out_root)
    sources = [_read_pose_file(p) for p in poses] if poses is not None else [None] * sequences
    children = np.random.SeedSequence(seed).spawn(len(sources))
    out_root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_root.name}.", dir=out_root.parent))
    try:
        (staging / "poses").mkdir()
        jobs = [(staging, i, child, source, frames, (width, height), progress)
                for i, (child, source) in enumerate(zip(children, sources))]
        workers = min(len(jobs), workers or os.cpu_count() or 1)
        if workers > 1:
            import multiprocessing
            with multiprocessing.get_context("fork" if os.name == "posix" else "spawn").Pool(workers) as pool:
                pool.map(_render_one, jobs, chunksize=1)
        else:
            for job in jobs:
                _render_one(job)
        swap_in_directory(staging, out_root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out_root


# ---------------------------------------------------------------------------------------------- command line


def _size(text):
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must be WxH, e.g. 128x48, got {text!r}") from None
    return width, height


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--out", required=True, type=Path, help="root of the KITTI-layout data set to write")
    parser.add_argument("--sequences", type=int, default=8, help="simulated sequences (default 8)")
    parser.add_argument("--frames", type=int, default=400,
                        help="frames per sequence (default 400; with --poses 0 keeps whole trajectories)")
    parser.add_argument("--size", type=_size, default=(128, 48), help="image size WxH (default 128x48)")
    parser.add_argument("--seed", type=int, default=0, help="the data set is a function of the seed (default 0)")
    parser.add_argument("--poses", nargs="+", type=Path, default=None,
                        help="KITTI pose files to drive instead of simulated trajectories, one sequence each")
    parser.add_argument("--workers", type=int, default=None, help="rendering processes (default: CPUs)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def run(args: argparse.Namespace) -> Path:
    root = render_dataset(args.out, sequences=args.sequences, frames=args.frames, size=args.size, seed=args.seed,
                          poses=args.poses, progress=not args.quiet,
                          workers=args.workers)
    print(f"synth: wrote {root}")
    return root


def main(argv=None):
    parser = argparse.ArgumentParser(prog="distancenet synth", description=__doc__.split("\n")[0])
    run(add_arguments(parser).parse_args(argv))


if __name__ == "__main__":
    main()
