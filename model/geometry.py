"""Grasp poses and rotation metrics, numpy only (importable without torch).

Conventions (the project's, as in README.md):
- grasp frame: x = approach (palm towards object), y = closing direction, z = x × y;
  origin at the centre of the closing region;
- Euler angles as in the paper: R = Rz(r_z) · Ry(r_y) · Rx(r_x), r_y in [-π/2, π/2];
- quaternions are (x, y, z, w), as in PyBullet and scipy;
- a parallel-jaw grasp is two-fold symmetric about x: roll r_x and r_x + π are one grasp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Right-multiplying by this flips the roll by π: columns become (x, -y, -z).
ROLL_FLIP = np.diag([1.0, -1.0, -1.0])


# --------------------------------------------------------------------------- Euler / matrices


def euler_to_matrix(angles: np.ndarray) -> np.ndarray:
    """(..., 3) angles (r_x, r_y, r_z) -> (..., 3, 3) rotation R = Rz · Ry · Rx."""
    angles = np.asarray(angles, dtype=np.float64)
    rx, ry, rz = angles[..., 0], angles[..., 1], angles[..., 2]
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    R = np.empty(angles.shape[:-1] + (3, 3))
    R[..., 0, 0] = cz * cy
    R[..., 0, 1] = cz * sy * sx - sz * cx
    R[..., 0, 2] = cz * sy * cx + sz * sx
    R[..., 1, 0] = sz * cy
    R[..., 1, 1] = sz * sy * sx + cz * cx
    R[..., 1, 2] = sz * sy * cx - cz * sx
    R[..., 2, 0] = -sy
    R[..., 2, 1] = cy * sx
    R[..., 2, 2] = cy * cx
    return R


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) angles (r_x, r_y, r_z), r_y in [-π/2, π/2].

    At gimbal lock (approach along ±z) r_x is set to 0 and r_z absorbs the roll.
    """
    R = np.asarray(R, dtype=np.float64)
    ry = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    locked = np.abs(R[..., 2, 0]) > 1.0 - 1e-9
    rz = np.where(locked, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0]))
    rx = np.where(locked, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    return np.stack([rx, ry, rz], axis=-1)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternions (x, y, z, w) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # Four candidate forms; pick per rotation the one with the largest (best conditioned) pivot.
    cand = np.stack(
        [
            np.stack(
                [
                    1 + m00 - m11 - m22,
                    R[..., 0, 1] + R[..., 1, 0],
                    R[..., 0, 2] + R[..., 2, 0],
                    R[..., 2, 1] - R[..., 1, 2],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 0, 1] + R[..., 1, 0],
                    1 - m00 + m11 - m22,
                    R[..., 1, 2] + R[..., 2, 1],
                    R[..., 0, 2] - R[..., 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 0, 2] + R[..., 2, 0],
                    R[..., 1, 2] + R[..., 2, 1],
                    1 - m00 - m11 + m22,
                    R[..., 1, 0] - R[..., 0, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 2, 1] - R[..., 1, 2],
                    R[..., 0, 2] - R[..., 2, 0],
                    R[..., 1, 0] - R[..., 0, 1],
                    1 + m00 + m11 + m22,
                ],
                -1,
            ),
        ],
        axis=-2,
    )
    pivot = np.argmax(np.stack([m00 - m11 - m22, m11 - m00 - m22, m22 - m00 - m11, m00 + m11 + m22], -1), axis=-1)
    q = np.take_along_axis(cand, pivot[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), not necessarily unit -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit axes (u, v) that with the unit `normal` make a right-handed frame (u × v = normal)."""
    helper = np.eye(3)[np.argmin(np.abs(normal))]  # the world axis least along the normal
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def rotation_from_approach_closing(approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
    """Grasp rotation with x = approach and y = closing (closing is orthogonalised against x)."""
    x = np.asarray(approach, dtype=np.float64)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.asarray(closing, dtype=np.float64)
    y = y - np.sum(y * x, axis=-1, keepdims=True) * x
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


# --------------------------------------------------------------------------- rotation metrics
#
# ||I - R1 R2ᵀ||_F² = 6 - 2 tr(R1 R2ᵀ) = 6 - 2 Σ_ij R1_ij R2_ij, so every metric below works on
# the elementwise product sum, which is cheap and vectorises over pairs.

_D_SCALE = 2.0 * np.sqrt(2.0)


def _trace_to_d(tr: np.ndarray) -> np.ndarray:
    frob = np.sqrt(np.clip(6.0 - 2.0 * tr, 0.0, 8.0))
    return np.arcsin(np.clip(frob / _D_SCALE, 0.0, 1.0))


def _traces(R1: np.ndarray, R2: np.ndarray, symmetric: bool) -> np.ndarray:
    """tr(R1 R2ᵀ) broadcast over leading dims; symmetric takes the larger over R2's roll flip."""
    col = np.einsum("...ij,...ij->...j", R1, R2)  # per-column dot products
    if not symmetric:
        return col.sum(-1)
    return col[..., 0] + np.abs(col[..., 1] + col[..., 2])


def _pairwise_traces(R1: np.ndarray, R2: np.ndarray, symmetric: bool) -> np.ndarray:
    col = np.einsum("mij,nij->mnj", R1, R2)
    if not symmetric:
        return col.sum(-1)
    return col[..., 0] + np.abs(col[..., 1] + col[..., 2])


def rotation_distance(R1: np.ndarray, R2: np.ndarray, symmetric: bool = False) -> np.ndarray:
    """The paper's d(R1, R2) = arcsin(||I − R1R2ᵀ||_F / (2√2)) in [0, π/2], elementwise.

    It equals half the geodesic angle. With symmetric=True the roll-flipped R2 is also tried.
    """
    return _trace_to_d(_traces(np.asarray(R1), np.asarray(R2), symmetric))


def pairwise_rotation_distance(R1: np.ndarray, R2: np.ndarray, symmetric: bool = False) -> np.ndarray:
    """(M, 3, 3) and (N, 3, 3) -> (M, N) matrix of d."""
    return _trace_to_d(_pairwise_traces(np.asarray(R1), np.asarray(R2), symmetric))


def trace_threshold(max_d: float) -> float:
    """The tr(R1 R2ᵀ) above which d(R1, R2) < max_d (radians): avoids arcsin on hot paths."""
    return 3.0 - 4.0 * np.sin(max_d) ** 2


# The paper's "same grasp": within 2 cm and 5° in d. NMS suppresses within it (model.nms), and
# AP_H counts a detection as matched within it (model.metrics; AP_E allows 10°).
SAME_GRASP_DISTANCE = 0.02  # m
SAME_GRASP_ANGLE_DEG = 5.0  # d, symmetric in the roll flip


def within_pose_threshold(
    pos_a: np.ndarray, rot_a: np.ndarray, pos_b: np.ndarray, rot_b: np.ndarray, max_dist: float, max_d: float
) -> np.ndarray:
    """(M, N) bool: grasp a_m lies within max_dist (m) and max_d (rad, in d, symmetric) of b_n."""
    diff = np.asarray(pos_a)[:, None, :] - np.asarray(pos_b)[None, :, :]
    close = np.einsum("mnk,mnk->mn", diff, diff) < max_dist**2
    return close & (_pairwise_traces(np.asarray(rot_a), np.asarray(rot_b), True) > trace_threshold(max_d))


# --------------------------------------------------------------------------- grasp arrays


@dataclass
class Grasps:
    """A set of N grasps as arrays, in some stated frame (grasp frame convention above)."""

    position: np.ndarray  # (N, 3) metres: the centre of the closing region
    rotation: np.ndarray  # (N, 3, 3): columns are approach, closing, and their cross product
    width: np.ndarray  # (N,) metres: opening needed (<= the gripper's maximum)
    score: np.ndarray  # (N,) higher is better

    def __post_init__(self) -> None:
        self.position = np.asarray(self.position, dtype=np.float64).reshape(-1, 3)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(-1, 3, 3)
        n = len(self.position)
        self.width = np.broadcast_to(np.asarray(self.width, dtype=np.float64), (n,)).copy()
        self.score = np.broadcast_to(np.asarray(self.score, dtype=np.float64), (n,)).copy()
        if len(self.rotation) != n:
            raise ValueError(f"{n} positions but {len(self.rotation)} rotations")

    def __len__(self) -> int:
        return len(self.position)

    def __getitem__(self, index) -> Grasps:
        index = np.atleast_1d(np.arange(len(self))[index])
        return Grasps(self.position[index], self.rotation[index], self.width[index], self.score[index])

    @classmethod
    def empty(cls) -> Grasps:
        return cls(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0))

    @classmethod
    def from_euler(cls, position, angles, width, score=0.0) -> Grasps:
        return cls(position, euler_to_matrix(angles), width, score)

    @classmethod
    def concatenate(cls, parts: list[Grasps]) -> Grasps:
        if not parts:
            return cls.empty()
        return cls(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in ("position", "rotation", "width", "score"))
        )

    @property
    def approach(self) -> np.ndarray:
        return self.rotation[:, :, 0]

    @property
    def closing(self) -> np.ndarray:
        return self.rotation[:, :, 1]

    def quaternion(self) -> np.ndarray:
        return matrix_to_quaternion(self.rotation)

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> Grasps:
        """The same grasps expressed after applying x -> rotation @ x + translation."""
        rotation = np.asarray(rotation, dtype=np.float64)
        return Grasps(
            self.position @ rotation.T + np.asarray(translation, dtype=np.float64),
            np.einsum("ij,njk->nik", rotation, self.rotation),
            self.width,
            self.score,
        )

    def sorted_by_score(self) -> Grasps:
        return self[np.argsort(-self.score, kind="stable")]

    RECORD_KEYS = ("position", "rotation", "quaternion", "approach", "closing", "width", "score")

    def to_records(self) -> list[dict]:
        """One JSON-ready dict per grasp (the service's wire format): position, rotation (rows of
        the matrix), quaternion (x, y, z, w), approach, closing, width, score."""
        columns = zip(
            self.position.tolist(),
            self.rotation.tolist(),
            self.quaternion().tolist(),
            self.approach.tolist(),
            self.closing.tolist(),
            self.width.tolist(),
            self.score.tolist(),
        )
        return [dict(zip(self.RECORD_KEYS, values)) for values in columns]

    @classmethod
    def from_records(cls, records: list[dict]) -> Grasps:
        """The inverse of to_records; the rotation matrix is authoritative (quaternion, approach and
        closing are derived from it and ignored)."""
        if not records:
            return cls.empty()
        return cls(
            *(np.array([r[k] for r in records], dtype=np.float64) for k in ("position", "rotation", "width", "score"))
        )

    # ------------------------------------------------------------------ npz (one layout)
    # Datasets (docs/contracts.md) and the label cache both store grasps as these arrays.

    def to_npz(self, dtype=np.float64, score: bool = True) -> dict[str, np.ndarray]:
        """grasp_position (N, 3), grasp_rotation (N, 3, 3), grasp_width (N,) and, with `score`,
        grasp_score (N,), as `dtype`: the arrays to pass to np.savez beside any others."""
        arrays = {"grasp_position": self.position, "grasp_rotation": self.rotation, "grasp_width": self.width}
        if score:
            arrays["grasp_score"] = self.score
        return {k: v.astype(dtype) for k, v in arrays.items()}

    @classmethod
    def from_npz(cls, arrays, index=None, source: str = "npz") -> Grasps:
        """The grasps of `arrays` (np.load's result or a dict) in the layout of `to_npz`, the
        rows `index` selects (all when None). A missing grasp_width or grasp_score reads as 0.
        A missing or misshapen array is a ValueError naming `source` and the key."""
        shapes = {"grasp_position": (3,), "grasp_rotation": (3, 3), "grasp_width": (), "grasp_score": ()}
        keys = set(arrays.keys())
        for key in ("grasp_position", "grasp_rotation"):
            if key not in keys:
                raise ValueError(f"{source}: missing array {key!r}")
        n = len(arrays["grasp_position"])
        out = {}
        for key, shape in shapes.items():
            if key not in keys:
                continue
            value = np.asarray(arrays[key])
            if value.shape != (n, *shape) or not np.issubdtype(value.dtype, np.floating):
                raise ValueError(
                    f"{source}: {key} has shape {value.shape} dtype {value.dtype}, expected {(n, *shape)} float"
                )
            out[key] = value if index is None else value[index]
        width, score = out.get("grasp_width", 0.0), out.get("grasp_score", 0.0)
        return cls(out["grasp_position"], out["grasp_rotation"], width, score)
