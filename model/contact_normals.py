"""How square each finger would meet the surface it closes on, estimated from the posted points.

A parallel hand holds what it squeezes only where the surface under each pad faces the pad within the
friction cone: at mu 0.5 the contact normal may lean at most atan(0.5) = 26.6 degrees off the closing
axis. Beyond that the squeeze pushes the object out of the hand (off-centre on a round body, on a
cone's slope, on a rim's corner) and it stays on the table when the hand lifts. In the simulated
clutter scenes this is most drops: the contacts of a dropped grasp lean past the cone, those of a held
one almost never do (scripts/replay_clutter.py measures both).

For each grasp and each finger, the points between the open fingers that the closing finger meets first
are those within CONTACT_BAND of the extreme y (along the closing axis) on its side. The side is judged
only where the seen surface goes on outwards from there: a point next to the pad (within NORMAL_RADIUS
of its footprint) lies between OUTWARD_SEEN and NORMAL_RADIUS farther out along the closing axis. Then
the finger lands on a slope that widens beyond it, and the slope was seen. Where nothing seen lies
beyond (a face square to the pad, or the rim of what one view saw, with a face nobody saw behind it),
nothing is known against the grasp. A point's surface normal is the axis of least spread of its
neighbours within NORMAL_RADIUS. The points are the objects' (the detector gives the workspace crop less
the keep-out boxes): a table seen densely beside a thin object would tilt its edge normals past the cone
and, lying beyond the edge, make a side judged that the object's own points leave unjudged. A seen
surface nearly parallel to the closing axis (|cos| below SLIDING_COS) is not where the finger lands: the
pad slides along it (a box's top face, where the pad's edge crosses it) and meets whatever lies beyond,
unseen. A judged finger's alignment is the median |cos| between the closing axis and the normals of its
other contacts.

With outlines (FaceOutlines, the service's outline_check), a finger whose first contact slides on a seen
face is judged too: taking the object's sides to stand square to that face (a card, a box, a disc lying
flat, seen from above), by where the pad meets the face's outline. A side the view did not see is then
judged by the face it bounds; a shape whose sides do not stand square to it (a cone, a lying rod's round
flank) is judged as if they did.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError, cKDTree

from .geometry import Grasps
from .gripper import DEFAULT_GRIPPER, GripperSpec, grasp_frame_coordinates

CONTACT_BAND = 0.002  # m: points this close to a side's extreme y are where its finger lands
NORMAL_RADIUS = 0.008  # m: the neighbourhood a normal is fitted to (a finger pad is 20 mm tall)
NORMAL_NEIGHBOURS = 16  # at most this many nearest neighbours within NORMAL_RADIUS fit a normal
MIN_NEIGHBOURS = 6  # fewer fit no plane: the point is not judged
OUTWARD_SEEN = 0.002  # m: the seen surface must reach this far beyond the first contact to be judged
SLIDING_COS = 0.5  # a surface more than 60 degrees off square to the pad: the finger slides along it
GRASP_BLOCK = 64  # grasps per (3, grasps, points) coordinate block
# The simulated (and a typical rubber-padded) finger's friction against household goods is mu 0.5: a
# contact normal within atan(0.5) = 26.6 degrees of the closing axis holds.
MIN_PAD_COS = float(np.cos(np.arctan(0.5)))
# The seen face a sliding first contact lies on (FaceOutlines): points whose normals lie within FACE_COS of
# the contact's, within FACE_THICKNESS of its plane and FACE_RADIUS of it, joined to it through FACE_CELL squares.
FACE_COS = 0.9  # 26 degrees
FACE_THICKNESS = 0.003  # m
FACE_RADIUS = 0.04  # m: beyond the widest opening's half from a rim, so the near outline is all there
FACE_CELL = 0.004  # m: an empty square (a gap between two objects' faces, too) ends the face
MIN_FACE_POINTS = 8  # fewer make no outline
OUTLINE_SPAN = 0.004  # m of the outline either side of a contact that give the side's direction there


class SurfaceNormals:
    """Unit normals (sign arbitrary) of a cloud's points, fitted on demand and kept: NaN where fewer than
    MIN_NEIGHBOURS points lie within NORMAL_RADIUS."""

    def __init__(self, points: np.ndarray, radius: float = NORMAL_RADIUS):
        self.points, self.radius = points, radius
        self.tree = cKDTree(points)
        self.normals = np.full(points.shape, np.nan)
        self.fitted = np.zeros(len(points), dtype=bool)

    def __getitem__(self, idx: np.ndarray) -> np.ndarray:
        todo = np.unique(idx[~self.fitted[idx]])
        if len(todo):
            k = min(NORMAL_NEIGHBOURS, len(self.points))
            dist, nb = self.tree.query(self.points[todo], k=k, distance_upper_bound=self.radius)
            dist, nb = dist.reshape(len(todo), k), nb.reshape(len(todo), k)
            found = np.isfinite(dist)
            enough = found.sum(1) >= MIN_NEIGHBOURS
            nb = np.where(found, nb, todo[:, None])  # a missing neighbour counts as the point itself ...
            weight = found[..., None].astype(float)  # ... with no weight
            local = self.points[nb] * weight
            mean = local.sum(1) / np.maximum(weight.sum(1), 1)
            spread = (self.points[nb] - mean[:, None]) * weight
            axes = np.linalg.eigh(np.einsum("kni,knj->kij", spread, spread))[1]
            self.normals[todo] = np.where(enough[:, None], axes[:, :, 0], np.nan)  # the axis of least spread
            self.fitted[todo] = True
        return self.normals[idx]


class FaceOutlines:
    """The outlines of a cloud's seen faces, found on demand from a point on each and kept for every point on it.

    For the extruded shapes of household goods (a card, a box, a disc or a can lying flat) the sides stand
    square to the face one view sees, so where a finger sliding on that face meets the object is told by
    the face's outline: the side under the pad has the outline's outward normal there. A face is the points
    whose normals agree with the seed's and that lie in its plane (FACE_COS, FACE_THICKNESS), within
    FACE_RADIUS, and joined to the seed through FACE_CELL squares of its plane that hold one (touching at an
    edge or a corner); its outline the convex hull of them in that plane. A later seed on a face found
    before gets that face: a face is found once, not once per grasp."""

    def __init__(self, normals: SurfaceNormals):
        self.normals = normals
        self.found: list[tuple[np.ndarray, np.ndarray] | None] = []
        self.face_of = np.full(len(normals.points), -1)  # index into `found` of a point's face; -1 not yet

    def face(self, seed: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(unit normal, (K, 3) outline corners in order) of the face through point `seed`, or None."""
        if self.face_of[seed] < 0:
            members, outline = self._outline(seed)
            self.face_of[members] = len(self.found)
            self.found.append(outline)
        return self.found[self.face_of[seed]]

    def _outline(self, seed: int) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
        """(the points on the face through `seed`, its outline or None)."""
        points, tree = self.normals.points, self.normals.tree
        n = self.normals[np.array([seed])][0]
        if not np.isfinite(n).all():
            return np.array([seed]), None
        near = np.asarray(tree.query_ball_point(points[seed], FACE_RADIUS), dtype=np.int64)
        near = near[np.abs((points[near] - points[seed]) @ n) <= FACE_THICKNESS]
        near = near[np.abs(np.nan_to_num(self.normals[near] @ n)) >= FACE_COS]
        e1 = np.linalg.svd(np.eye(3) - np.outer(n, n))[0][:, 0]  # any in-plane axis, then the one across it
        e2 = np.cross(n, e1)
        flat = (points[near] - points[seed]) @ np.column_stack([e1, e2])
        cell = np.floor(flat / FACE_CELL).astype(np.int64)
        cell -= cell.min(0)
        grid = np.zeros(cell.max(0) + 1, dtype=bool)
        grid[cell[:, 0], cell[:, 1]] = True
        labels = ndimage.label(grid, structure=np.ones((3, 3)))[0]
        at = labels[cell[:, 0], cell[:, 1]]
        members = near[at == at[np.flatnonzero(near == seed)[0]]]
        if len(members) < MIN_FACE_POINTS:
            return np.array([seed]), None
        flat = points[members] @ np.column_stack([e1, e2])
        try:
            corners = ConvexHull(flat).vertices  # counter-clockwise
        except QhullError:  # the face's points on one line: no outline
            return members, None
        return members, (n, points[members[corners]])

    def side_cos(self, seed: int, position: np.ndarray, rotation: np.ndarray, sign: float, upper: np.ndarray) -> float:
        """|cos| between a finger's closing direction (`sign` times the grasp's y axis, outwards) and the side
        it meets first on the face through point `seed`; NaN if not known. The pad (the closing box's x and z
        half-extents `upper`) covers a strip of the face's plane; closing along the strip, it first meets the
        outline's farthest point within it. Where that is a corner, the side is the corner's edge nearer square
        to the pad (the object turns onto it); where the strip's border cuts the outline, the edge it cuts. An
        edge's direction is taken over OUTLINE_SPAN of the outline, so the short cuts a hull of sampled points
        makes across a corner are not taken for sides."""
        found = self.face(seed)
        if found is None:
            return np.nan
        n, corners = found
        closing = sign * rotation[:, 1]
        along = closing - (closing @ n) * n  # the closing direction in the face's plane
        in_plane = np.linalg.norm(along)
        if in_plane < 1e-9:
            return np.nan
        e1 = along / in_plane
        e2 = np.cross(n, e1)
        across = np.abs(rotation.T @ e2)  # the strip's half-width: the pad's footprint seen along e2
        half = upper[0] * across[0] + upper[2] * across[2]
        q = np.stack([(corners - position) @ e1, (corners - position) @ e2], 1)
        edge = np.roll(q, -1, axis=0) - q  # edge k runs from corner k to corner k + 1
        length = np.linalg.norm(edge, axis=1)
        start = np.concatenate([[0.0], np.cumsum(length)[:-1]])  # where each corner lies along the outline
        # Candidates for the first contact: the corners within the strip, and where its borders cut the outline.
        reach = np.where(np.abs(q[:, 1]) <= half, q[:, 0], -np.inf)
        arc, corner = start.copy(), np.ones(len(q), dtype=bool)
        for border in (half, -half):
            cut = np.flatnonzero((q[:, 1] - border) * (q[:, 1] + edge[:, 1] - border) < 0)
            t = (border - q[cut, 1]) / edge[cut, 1]
            reach = np.concatenate([reach, q[cut, 0] + t * edge[cut, 0]])
            arc = np.concatenate([arc, start[cut] + t * length[cut]])
            corner = np.concatenate([corner, np.zeros(len(cut), dtype=bool)])
        first = np.argmax(reach)
        if not reach[first] > 0:  # the outline does not reach out past the grasp centre on this side
            return np.nan

        def at(s):  # the outline's point at arc length s, going round
            s = s % (start[-1] + length[-1])
            k = min(np.searchsorted(start, s, side="right") - 1, len(q) - 1)
            return q[k] + edge[k] * (s - start[k]) / length[k]

        turn = 1.0 if np.sum(q[:, 0] * edge[:, 1] - q[:, 1] * edge[:, 0]) > 0 else -1.0  # counter-clockwise: 1

        def outward(d):  # the outward normal's share along e1 of a direction d along the outline
            return turn * d[1] / max(np.linalg.norm(d), 1e-12)

        here, before, after = at(arc[first]), at(arc[first] - OUTLINE_SPAN), at(arc[first] + OUTLINE_SPAN)
        lean = max(outward(here - before), outward(after - here)) if corner[first] else outward(after - before)
        return float(max(lean, 0.0) * in_plane)


def pad_alignment(
    points: np.ndarray,
    grasps: Grasps,
    gripper: GripperSpec = DEFAULT_GRIPPER,
    opening: float | None = None,
    normals: SurfaceNormals | None = None,
    band: float = CONTACT_BAND,
    outward: float = OUTWARD_SEEN,
    sliding: float = SLIDING_COS,
    outlines: FaceOutlines | None = None,
) -> np.ndarray:
    """(G, 2) median |cos| between the closing axis and the surface normals where each finger (+y, -y)
    lands; NaN where a side is not judged. `normals`: the cloud's SurfaceNormals, if they exist. With
    `outlines` (FaceOutlines over the same normals), a side whose first contact slides on a seen face is
    judged by that face's outline instead (FaceOutlines.side_cos)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.full((len(grasps), 2), np.nan)
    if not len(points) or not len(grasps):
        return out
    normals = SurfaceNormals(points) if normals is None else normals
    radius = normals.radius
    upper = gripper.closing_box(opening)[1]
    reach = float(np.linalg.norm(upper)) + radius  # the closing box's circumsphere and its neighbours
    near = np.flatnonzero(
        np.all((points >= grasps.position.min(0) - reach) & (points <= grasps.position.max(0) + reach), axis=1)
    )
    if not len(near):
        return out
    for start in range(0, len(grasps), GRASP_BLOCK):
        block = grasps[start : start + GRASP_BLOCK]
        x, y, z = grasp_frame_coordinates(points[near], block)  # each (grasps, points)
        beside = (np.abs(x) <= upper[0] + radius) & (np.abs(z) <= upper[2] + radius)  # next to a pad
        inside = (np.abs(x) <= upper[0]) & (np.abs(z) <= upper[2]) & (np.abs(y) <= upper[1])
        for side, sign in enumerate((1.0, -1.0)):
            s = sign * y  # outwards along this finger's closing direction
            first = np.where(inside, s, -np.inf).max(1, keepdims=True)
            beyond = beside & (s > first + outward) & (s <= first + radius)
            judged = np.flatnonzero(inside.any(1) & beyond.any(1))
            for g in judged:
                contacts = near[inside[g] & (s[g] >= first[g] - band)]
                cos = np.abs(normals[contacts] @ block.rotation[g][:, 1])
                cos = cos[np.isfinite(cos) & (cos >= sliding)]
                if len(cos):
                    out[start + g, side] = float(np.median(cos))
            if outlines is None:
                continue
            for g in np.flatnonzero(inside.any(1) & np.isnan(out[start : start + len(block), side])):
                seed = near[np.argmax(np.where(inside[g], s[g], -np.inf))]
                closing = sign * block.rotation[g][:, 1]
                if abs(normals[np.array([seed])][0] @ closing) < sliding:  # NaN (no normal) compares False
                    out[start + g, side] = outlines.side_cos(
                        int(seed), block.position[g], block.rotation[g], sign, upper
                    )
    return out


class PadCheck:
    """The antipodal test of a posted cloud (its normals fitted once, as needed): `misaligned` marks the
    grasps where a judged finger would land on a surface leaning beyond the friction cone; with `outlines`,
    the sides of seen faces' outlines judged too (FaceOutlines, each face found once)."""

    def __init__(self, points: np.ndarray, min_cos: float = MIN_PAD_COS, outlines: bool = False):
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.normals = SurfaceNormals(self.points) if len(self.points) else None
        self.outlines = FaceOutlines(self.normals) if outlines and self.normals is not None else None
        self.min_cos = min_cos

    def misaligned(self, grasps: Grasps, gripper: GripperSpec = DEFAULT_GRIPPER, opening=None) -> np.ndarray:
        if self.normals is None:
            return np.zeros(len(grasps), dtype=bool)
        alignment = pad_alignment(self.points, grasps, gripper, opening, normals=self.normals, outlines=self.outlines)
        return (np.nan_to_num(alignment, nan=1.0) < self.min_cos).any(axis=1)
