"""What a cloud's shape says about how it was posted: refusals for clouds nothing can be grasped
in, warnings for the usual mistakes (millimetres, a reversed or missing `up`).

Checked on the cloud the detector gets (after the scene options). A warning does not change the
grasps: it says what to fix, in the response's `warnings`.
"""

from __future__ import annotations

import numpy as np

from model.geometry import plane_axes

from .errors import invalid
from .scene import find_plane

# A workspace is a few metres across: a cloud wider than this is most likely in millimetres.
MAX_EXTENT_M = 20.0
# Spread (standard deviation along the principal axes) below which a cloud has no extent there.
MIN_SPREAD_M = 1e-4
# A cloud thinner than this across its flattest axis is a surface with nothing on it.
MIN_THICKNESS_M = 0.002
# The largest plane counts as the supporting one when it holds at least this share of the points.
SUPPORT_SHARE = 0.2
# ... and only when it looks like a table with things on it: the points off it lie on one side of it (all but
# SUPPORT_OTHER_SIDE of them); its points span the cloud (5th-95th percentile extent along both in-plane axes
# at least SUPPORT_SPAN of the whole cloud's) and those off it do not. Else it is an object's top face or a
# plane through a pile's tops, with a sparse table margin around it (on the evaluator's tray and table scenes,
# such planes spanned at most 0.66 of the cloud with one side clear, the tables at least 1.1), or a tray's rim
# with the table under it, and says nothing about `up`.
SUPPORT_OTHER_SIDE = 0.05
ON_PLANE = 0.01  # m: points this near the plane are on it
SUPPORT_SPAN = 0.9
MAX_TILT_DEG = 30.0
PLANE_ITERATIONS, PLANE_SAMPLE = 200, 5000  # a bounded cost per request (about 2 ms for 2048 points)
SHAPE_SAMPLE = 20_000  # the shape is measured on at most this many points (a fixed seed)


def check_cloud(points: np.ndarray, up, loc: list) -> list[dict]:
    """422 for a cloud of identical or collinear points; otherwise the warnings, each {code, message}."""
    if len(points) < 3:
        return []
    extent = float(np.ptp(points, axis=0).max())
    if len(points) > SHAPE_SAMPLE:
        points = points[np.random.default_rng(0).choice(len(points), SHAPE_SAMPLE, replace=False)]
    points = np.asarray(points, dtype=np.float64)
    spread = np.linalg.svd(points - points.mean(axis=0), compute_uv=False) / np.sqrt(len(points))
    if spread[0] < MIN_SPREAD_M:
        raise invalid(
            "degenerate cloud: all points are (nearly) the same point; post the points of the scene", loc, "degenerate"
        )
    if spread[1] < MIN_SPREAD_M:
        raise invalid("degenerate cloud: all points lie on one line; post the points of the scene", loc, "degenerate")
    warnings = []
    if extent > MAX_EXTENT_M:
        warnings.append(
            {
                "code": "millimetres",
                "message": f"the cloud is {extent:.4g} m across: coordinates must be "
                "metres; if they are millimetres, divide them by 1000",
            }
        )
    if spread[2] < MIN_THICKNESS_M:
        warnings.append(
            {
                "code": "planar",
                "message": f"the cloud is flat ({spread[2] * 1000:.2g} mm thick): a surface "
                "with no object on it; nothing there can be grasped",
            }
        )
        return warnings
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    plane = find_plane(points, up, None, iterations=PLANE_ITERATIONS, sample=PLANE_SAMPLE)
    if plane is None or plane[2] < SUPPORT_SHARE:
        return warnings
    normal, offset, share = plane
    height = points @ normal + offset
    on_plane = np.abs(height) <= ON_PLANE
    above = float(np.mean(height[~on_plane] > 0)) if not on_plane.all() else 1.0
    if min(above, 1.0 - above) > SUPPORT_OTHER_SIDE:
        return warnings
    axes = plane_axes(normal)
    whole = extents(points, axes)
    if not (extents(points[on_plane], axes) >= SUPPORT_SPAN * whole).all():  # not a table: a face, a pile's tops
        return warnings
    if (extents(points[~on_plane], axes) >= SUPPORT_SPAN * whole).all():  # a tray's rim, with the table under it
        return warnings
    tilt = float(np.degrees(np.arccos(np.clip(normal @ up, -1, 1))))
    towards_objects = normal if above >= 0.5 else -normal
    suggestion = (np.round(towards_objects, 3) + 0.0).tolist()  # + 0.0: no -0.0 in the message
    if tilt > MAX_TILT_DEG:
        warnings.append(
            {
                "code": "up_tilted",
                "message": f"the largest plane ({share:.0%} of the points) is {tilt:.0f}° "
                f"from perpendicular to `up`; if it is the table, pass up = {suggestion}, its normal "
                "towards the objects",
            }
        )
    elif towards_objects @ up < 0:
        warnings.append(
            {
                "code": "up_reversed",
                "message": f"most points off the supporting plane ({share:.0%} of the "
                f"points) lie below it along `up`: the objects would hang under the table; pass up = {suggestion}",
            }
        )
    return warnings


def extents(points: np.ndarray, axes) -> np.ndarray:
    """(len(axes),) the 5th-95th percentile extent of `points` along each axis; 0 for no points."""
    if not len(points):
        return np.zeros(len(axes))
    return np.array([np.subtract(*np.percentile(points @ axis, [95, 5])) for axis in axes])
