"""The Detector (docs/contracts.md): a checkpoint that maps (N, 3) clouds to grasps.

Preprocessing, all undone on the output grasps:
1. rotate the cloud so `up` (opposite to gravity, in the input frame) becomes +z: the network
   was trained on gravity-aligned clouds;
2. resample to the network's input size in a seeded random order (a fixed seed per call, so the
   same cloud gives the same grasps; the order depends only on N, so a translated cloud gets the
   same points);
3. centre on the mean of the resampled points.
Then one network pass for the whole batch, C2F decoding of every (point, cell), NMS (grasp_nms,
max_keep = top_k) and the widths of the kept grasps from the points in their closing regions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .c2f import decode_volume
from .checkpoint import load_checkpoint
from .data import resample_indices
from .geometry import Grasps
from .gripper import GripperSpec, required_opening
from .network import GDN
from .nms import grasp_nms

DEFAULT_CHECKPOINT = Path(__file__).parent / "checkpoints" / "default"
# Opening beyond the widest point found between the fingers, per side: room for sensing noise.
WIDTH_MARGIN = 0.005
# With max_opening, widths are measured on at most this many best-scored candidates: it bounds
# the latency (widths cost O(candidates × points)) when few grasps fit a narrow opening.
MAX_OPENING_SEARCH = 4096


@dataclass
class Detection:
    grasps: Grasps  # in the frame of the input points, best first
    points_used: int
    timings: dict = field(default_factory=dict)  # preprocess_s, network_s, decode_nms_s


def rotation_to_z(up) -> np.ndarray:
    """The smallest rotation taking the unit vector along `up` to +z."""
    u = np.asarray(up, dtype=np.float64).reshape(-1)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
        raise ValueError(f"up must be a finite non-zero 3-vector, got {up!r}")
    u = u / np.linalg.norm(u)
    c = u[2]
    if c < -1 + 1e-12:  # up = -z: half a turn about x
        return np.diag([1.0, -1.0, -1.0])
    v = np.array([u[1], -u[0], 0.0])  # u × z
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


class Detector:
    def __init__(self, model: GDN, gripper: GripperSpec, model_card: dict | None = None, checkpoint_hash: str = "", seed: int = 0,
                 threads: int | None = None):
        self.model = model.eval()
        self.gripper = gripper
        self.model_card = dict(model_card or {})
        self.checkpoint_hash = checkpoint_hash
        self.name = self.model_card.get("name", model.config.name)
        self.seed = seed
        if threads is not None:
            torch.set_num_threads(threads)

    @classmethod
    def load(cls, path=None, **kwargs) -> "Detector":
        model, gripper, card, sha = load_checkpoint(DEFAULT_CHECKPOINT if path is None else path)
        return cls(model, gripper, card, sha, **kwargs)

    @property
    def config(self) -> dict:
        return self.model.config.to_dict()

    @property
    def min_points(self) -> int:
        # Fewer distinct points than grasp points would make the grasp points repeat.
        return self.model.config.num_grasp_points

    def _check(self, points) -> np.ndarray:
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        if not np.issubdtype(pts.dtype, np.number):
            raise ValueError(f"points must be numeric, got dtype {pts.dtype}")
        pts = pts.astype(np.float64)
        if not np.all(np.isfinite(pts)):
            raise ValueError("points hold non-finite values (NaN or inf)")
        if len(pts) < self.min_points:
            raise ValueError(f"need at least {self.min_points} points, got {len(pts)}")
        return pts

    def detect(self, points, top_k: int = 10, **kwargs) -> Detection:
        return self.detect_batch([points], top_k, **kwargs)[0]

    def detect_batch(self, clouds, top_k: int = 10, *, up=(0, 0, 1), max_opening: float | None = None,
                     nms_distance: float = 0.02, nms_angle_deg: float = 5.0) -> list[Detection]:
        if isinstance(clouds, np.ndarray) and clouds.ndim == 2:
            raise ValueError("detect_batch takes a list of (N, 3) clouds; use detect for one cloud")
        if int(top_k) < 1:
            raise ValueError(f"top_k must be >= 1, got {top_k}")
        if max_opening is not None and not (np.isfinite(max_opening) and max_opening > 0):
            raise ValueError(f"max_opening must be a positive number of metres, got {max_opening!r}")
        if not (nms_distance >= 0 and nms_angle_deg >= 0):
            raise ValueError("nms_distance and nms_angle_deg must be >= 0")
        if len(clouds) == 0:
            return []
        t0 = time.perf_counter()
        rot = rotation_to_z(up)
        n_in = self.model.config.num_points
        prepared, centres = [], []
        for cloud in clouds:
            pts = self._check(cloud) @ rot.T
            pts = pts[resample_indices(len(pts), n_in, np.random.default_rng(self.seed))]
            centre = pts.mean(0)
            prepared.append(pts - centre)
            centres.append(centre)
        batch = torch.from_numpy(np.stack(prepared).astype(np.float32))
        t1 = time.perf_counter()
        with torch.inference_mode():
            volume = self.model(batch)
            pos, rots, scores = decode_volume(volume, batch[:, : self.model.config.num_grasp_points], self.gripper, self.model.config.cos_roll)
        t2 = time.perf_counter()
        out = []
        for b, cloud in enumerate(clouds):
            cand = Grasps(pos[b].numpy(), rots[b].numpy(), self.gripper.max_opening, scores[b].numpy())
            kept = self._select(cand, prepared[b], int(top_k), max_opening, nms_distance, nms_angle_deg)
            # Back to the input frame: x_in = rotᵀ (x_model + centre).
            out.append(Detection(kept.transformed(rot.T, rot.T @ centres[b]), len(cloud), {}))
        t3 = time.perf_counter()
        for d in out:  # one network pass serves the batch: every detection reports the batch's times
            d.timings = {"preprocess_s": t1 - t0, "network_s": t2 - t1, "decode_nms_s": t3 - t2}
        return out

    def _select(self, cand: Grasps, points: np.ndarray, top_k: int, max_opening, nms_distance, nms_angle_deg) -> Grasps:
        """NMS + top-k; with max_opening, grasps needing a wider opening are dropped before NMS.

        Greedy NMS over a score-ordered prefix keeps exactly what full NMS keeps within that prefix,
        so widths are measured on a growing prefix until top_k survive or candidates run out.
        """
        if max_opening is None:
            kept = grasp_nms(cand, nms_distance, nms_angle_deg, max_keep=top_k)
            kept.width = required_opening(points, kept, self.gripper, WIDTH_MARGIN)
            return kept
        ranked = cand.sorted_by_score()[:MAX_OPENING_SEARCH]
        ranked.width = np.full(len(ranked), np.nan)
        done, size = 0, 16 * top_k
        while True:
            size = min(size, len(ranked))
            ranked.width[done:size] = required_opening(points, ranked[done:size], self.gripper, WIDTH_MARGIN)
            done = size
            prefix = ranked[:size]
            kept = grasp_nms(prefix[prefix.width <= max_opening], nms_distance, nms_angle_deg, max_keep=top_k)
            if len(kept) >= top_k or size == len(ranked):
                return kept
            size *= 4
