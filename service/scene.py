"""Scene clouds: voxel downsampling and removal of the supporting plane (the table).

Both are deterministic (RANSAC draws from a fixed seed), so the same cloud gives the same grasps.
tests/test_service_formats.py compares them with Open3D's voxel_down_sample and segment_plane.
"""

from __future__ import annotations

import numpy as np

TABLE_DISTANCE = 0.005  # metres: points this close to the plane are the table's
TABLE_MAX_TILT_DEG = 30.0  # a supporting plane's normal is within this angle of `up`
RANSAC_ITERATIONS = 200
RANSAC_SAMPLE = 20_000  # planes are scored on at most this many points: bounded cost per request
RANSAC_SEED = 0
PLANES_PER_PASS = 25


def voxel_down_sample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel, the mean of its points (as Open3D's voxel_down_sample; voxels
    start half a voxel below the cloud's minimum), in the order of the voxels' indices."""
    if len(points) == 0:
        return points
    origin = points.min(axis=0).astype(np.float64) - voxel_size / 2
    keys = np.floor((points - origin) / voxel_size).astype(np.int64)
    # one integer per voxel (row-major over the cloud's voxel grid): a 1-D unique is many times faster
    dims = keys.max(axis=0) + 1
    linear = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, group, counts = np.unique(linear, return_inverse=True, return_counts=True)
    group = group.reshape(-1)
    sums = np.stack(
        [np.bincount(group, weights=points[:, k].astype(np.float64), minlength=len(counts)) for k in range(3)], 1
    )
    return sums / counts[:, None]


def find_plane(
    points: np.ndarray,
    up,
    max_tilt_deg: float | None,
    distance: float = TABLE_DISTANCE,
    iterations: int = RANSAC_ITERATIONS,
    sample: int = RANSAC_SAMPLE,
) -> tuple[np.ndarray, float, float] | None:
    """The plane that holds the most points (RANSAC, fixed seed, then a least-squares fit to its
    inliers) as (unit normal n with n·up >= 0, offset d: n·p + d = 0, the fraction of points on it);
    with max_tilt_deg, only planes whose normal is within that angle of `up`. None if none holds 3 points."""
    if len(points) < 3:
        return None
    rng = np.random.default_rng(RANSAC_SEED)
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    pts = points.astype(np.float64)
    scored = pts[rng.choice(len(pts), sample, replace=False)] if len(pts) > sample else pts
    # Every candidate plane at once (a triple with a repeated point has no normal and is skipped).
    a, b, c = (pts[i] for i in rng.integers(0, len(pts), (3, iterations)))
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    usable = length > 1e-12
    normals[usable] /= length[usable, None]
    normals[normals @ up < 0] *= -1
    if max_tilt_deg is not None:
        usable &= normals @ up >= np.cos(np.radians(max_tilt_deg))
    offsets = -np.einsum("ij,ij->i", normals, a)
    counts = np.full(iterations, -1)
    # Planes × points, so that each plane's count runs along a contiguous row (counting down
    # columns took 1.7 times as long). The same 3-term products: bit for bit the column form's
    # distances with OpenBLAS, and the same counts on 28 test clouds.
    scored_t = np.ascontiguousarray(scored.T)
    for lo in range(0, iterations, PLANES_PER_PASS):  # bounded scratch: sample × PLANES_PER_PASS
        hi = min(iterations, lo + PLANES_PER_PASS)
        counts[lo:hi] = np.count_nonzero(np.abs(normals[lo:hi] @ scored_t + offsets[lo:hi, None]) < distance, axis=1)
    counts[~usable] = -1
    pick = int(np.argmax(counts))
    if counts[pick] < 3:
        return None
    best = normals[pick], float(offsets[pick])
    normal, offset = best
    on_plane = np.abs(pts @ normal + offset) < distance
    inliers = pts[on_plane]
    centre = inliers.mean(axis=0)
    refined = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
    refined = refined if refined @ up >= 0 else -refined
    return refined, -float(refined @ centre), float(on_plane.mean())


def find_table(points: np.ndarray, up, distance: float = TABLE_DISTANCE) -> tuple[np.ndarray, float] | None:
    """The supporting plane: the fullest plane within TABLE_MAX_TILT_DEG of perpendicular to `up`."""
    plane = find_plane(points, up, TABLE_MAX_TILT_DEG, distance)
    return None if plane is None else plane[:2]


def remove_table(points: np.ndarray, up, distance: float = TABLE_DISTANCE) -> np.ndarray:
    """The points above the supporting plane (farther than `distance` from it along its normal);
    the cloud unchanged when no plane is found."""
    plane = find_table(points, up, distance)
    if plane is None:
        return points
    normal, offset = plane
    return points[points.astype(np.float64) @ normal + offset > distance]


def prepare_scene(points: np.ndarray, up, table: bool, voxel_size: float | None) -> np.ndarray:
    """A posted cloud with the scene options applied: the table removed, then downsampled (float32)."""
    if table:
        points = remove_table(points, up)
    if voxel_size:
        points = voxel_down_sample(points, voxel_size)
    return np.ascontiguousarray(points, dtype=np.float32)
