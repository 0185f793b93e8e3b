"""The Detector (docs/contracts.md): a checkpoint that maps (N, 3) clouds to grasps.

It owns every step from a posted cloud to the grasps a caller may use (predict, then process,
then select, as VGN does):
1. crop to the workspace box, if one is given (a box holding fewer than min_points points is an
   empty answer, not an error: the caller chose the box);
2. rotate the cloud so `up` (opposite to gravity, in the input frame) becomes +z: the network
   was trained on gravity-aligned clouds;
3. resample to the network's input size in a seeded random order (a fixed seed per call, so the
   same cloud gives the same grasps; the order depends only on N, so a translated cloud gets the
   same points), and centre on the mean of the resampled points;
4. the network, NETWORK_CHUNK clouds per pass, and C2F decoding of every (point, cell);
5. selection (`_select`): candidates best first; with max_opening those needing a wider opening
   are dropped; greedy NMS; with collision_check those whose open gripper contains a point of
   the whole posted cloud (also outside the workspace) are dropped, and with `keep_out` boxes
   those whose open hand enters one, at the grasp or on its way in (solids); when no candidate
   passes the collision check, the candidates moved back along their approach by 5 mm, then 1, 2
   and 3 cm are tried (`_backed_off`, Detection.backed_off); with camera_position, those whose
   fingers sweep through space just behind a surface the camera saw, where a hidden neighbour may be
   (model.occlusion), and
   with antipodal_check those whose fingers would land on a surface leaning beyond the friction cone (with
   outline_check also judged on the outlines of seen faces; model.contact_normals), and
   with complete_hidden also those whose hand holds the guessed unseen side of what it grasps (model.completion);
   the first top_k survivors,
   with their widths. Everything but the network's output is undone on the grasps, which come
   back in the frame of the input points.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .c2f import decode_volume
from .checkpoint import WEIGHTS, load_checkpoint
from .completion import HiddenSides
from .contact_normals import PadCheck
from .data import resample_indices
from .geometry import SAME_GRASP_ANGLE_DEG, SAME_GRASP_DISTANCE, Grasps
from .gripper import (
    PRE_GRASP_BACKOFF,
    CloudIndex,
    GripperSpec,
    body_reach,
    hand_hull,
    held_counts,
    hull_enters_boxes,
    required_opening,
)
from .network import GDN
from .nms import GreedyNMS, best_first, nms_indices
from .occlusion import MAX_OCCLUSION_DEPTH, OCCLUSION_DEPTH, SURFACE_THICKNESS, OcclusionMap

log = logging.getLogger(__name__)

DEFAULT_CHECKPOINT = Path(__file__).parent / "checkpoints" / "default"
# Opening beyond the widest point found between the fingers, per side: room for sensing noise.
WIDTH_MARGIN = 0.005
# With a filter (max_opening, collision_check), only this many best-scored candidates are
# examined: widths cost O(candidates × points), so it bounds the latency when few grasps pass.
MAX_SEARCH = 4096
# Clouds per network pass in detect_batch: on CPU a pass over more is slower per cloud than one
# pass per cloud (bench/bench_service.py, batch against single requests).
NETWORK_CHUNK = 1
# With collision_check, when no candidate is free: moved back along their approach by these (m), one after the
# other, keeping those that still hold this many of the network's points between the fingers (_backed_off). The
# 5 mm step first: a 6 mm domino lying flat is held only by fingertips that reach below its top. Each step may
# test a third of one more collision budget, as each of the three did before it: with a seventh each (2.5 mm
# steps), steps that found nothing within their share left flat objects with no grasp at all.
BACKOFF_STEPS = (0.005, 0.01, 0.02, 0.03)
BACKOFF_STEP_BUDGET = 1 / 3
# With complete_hidden, at most this many grasps per cloud are judged by its test (about 10 ms each,
# bench/bench_filters.py); the search ends there, so a request whose candidates it keeps refusing stays bounded.
MAX_HIDDEN_TESTS = 512
MAX_COLLISION_MARGIN = 0.05  # m: a clearance beyond this would leave no grasp on most objects
MAX_KEEP_OUT_BOXES = 64  # a bin's walls and a table need 5; each box costs a pass over the points
MIN_HELD_POINTS = 10
# Candidates taken through the filters at a time: NMS's block, and few enough that a search that
# ends early does little work past the last grasp it needed.
SEARCH_BLOCK = 128
# Coordinates are metres; a bound keeps arithmetic far from float overflow (a posted 1e300 would
# turn into inf inside the network) while being far beyond any robot's workspace.
MAX_ABS_COORDINATE = 1000.0
MIN_UP_NORM = 1e-6


class DetectorInputError(ValueError):
    """Bad input to detect/detect_batch; `field` names the argument, `row` the first bad point."""

    def __init__(
        self, message: str, field: str, row: int | None = None, cloud: int | None = None, kind: str = "value_error"
    ):
        super().__init__(message)
        self.field, self.row, self.cloud, self.kind = field, row, cloud, kind


class CheckpointError(ValueError):
    """A checkpoint that cannot serve: the message names the file and what was expected."""


class DeviceError(ValueError):
    """The device asked for is not there (e.g. cuda on a machine without a GPU)."""


@dataclass
class Detection:
    grasps: Grasps  # in the frame of the input points, best first
    points_received: int
    points_in_workspace: int
    points_used: int  # given to the network (resampled to its input size); 0 when the workspace held too few
    timings: dict = field(default_factory=dict)  # preprocess_s, network_s, decode_nms_s, collision_s
    backed_off: float = 0.0  # m the grasps were moved back along their approach (Detector._backed_off); 0: not
    # The collision budget (max_collision_tests) ran out before top_k free grasps were found: more may be free.
    budget_spent: bool = False


def check_box(box, what: str, field: str) -> None:
    """A (lower, upper) box of two 3-vectors, lower <= upper; else DetectorInputError naming `field`.
    `what`: the two corners' names in the message, e.g. "workspace_min {} exceeds workspace_max {}"."""
    lo, hi = (np.asarray(c, dtype=np.float64) for c in box)
    if lo.shape != (3,) or hi.shape != (3,) or (lo > hi).any():
        raise DetectorInputError(what.format(lo.tolist(), hi.tolist()), field)


def in_box(points: np.ndarray, box) -> np.ndarray:
    """(N,) bool: the point lies in the axis-aligned box (lower, upper corners), faces included."""
    lo, hi = (np.asarray(c, dtype=np.float64) for c in box)
    return np.all((points >= lo) & (points <= hi), axis=1)


def in_boxes(points: np.ndarray, boxes) -> np.ndarray:
    """(N,) bool: the point lies in one of the boxes."""
    out = np.zeros(len(points), dtype=bool)
    for box in boxes:
        out |= in_box(points, box)
    return out


def rotation_to_z(up) -> np.ndarray:
    """The smallest rotation taking the unit vector along `up` to +z."""
    u = np.asarray(up, dtype=np.float64).reshape(-1)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < MIN_UP_NORM:
        raise DetectorInputError(
            f"up {u.tolist()} has no direction: it must be a finite 3-vector of length at least {MIN_UP_NORM:g}", "up"
        )
    u = u / np.linalg.norm(u)
    c = u[2]
    if c < -1 + 1e-12:  # up = -z: half a turn about x
        return np.diag([1.0, -1.0, -1.0])
    v = np.array([u[1], -u[0], 0.0])  # u × z
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def check_weights(model: GDN, path: Path) -> None:
    """Refuse weights with NaN or infinite values: they load, but every grasp would be NaN."""
    for name, tensor in model.state_dict().items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise CheckpointError(
                f"{path}: tensor {name!r} holds {bad} NaN or infinite values; expected finite weights"
            )


class Detector:
    def __init__(
        self,
        model: GDN,
        gripper: GripperSpec,
        model_card: dict | None = None,
        checkpoint_hash: str = "",
        seed: int = 0,
        threads: int | None = None,
        device: str = "cpu",
    ):
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise DeviceError(f"device {device!r} asked for, but torch sees no CUDA device (torch.cuda.is_available())")
        self.model = model.to(self.device).eval()
        self.gripper = gripper
        self.model_card = dict(model_card or {})
        self.checkpoint_hash = checkpoint_hash
        self.name = self.model_card.get("name", model.config.name)
        self.seed = seed
        if threads is not None:
            torch.set_num_threads(threads)

    @classmethod
    def load(cls, path=None, **kwargs) -> Detector:
        """The checkpoint folder at `path` (default: the shipped one); CheckpointError names what is wrong."""
        path = Path(DEFAULT_CHECKPOINT if path is None else path)
        try:
            model, gripper, card, sha = load_checkpoint(path)
        except CheckpointError:
            raise
        except ValueError as exc:  # load_checkpoint's own messages already name the folder
            raise CheckpointError(str(exc)) from None
        except Exception as exc:  # noqa: BLE001 (safetensors, torch, JSON each raise their own: name the file instead)
            raise CheckpointError(
                f"{path}: cannot load the checkpoint ({type(exc).__name__}: {str(exc)[:300]}); expected {WEIGHTS} in "
                "safetensors format holding the GDN weights that config.json describes"
            ) from None
        check_weights(model, path / WEIGHTS)
        return cls(model, gripper, card, sha, **kwargs)

    @property
    def config(self) -> dict:
        return self.model.config.to_dict()

    @property
    def min_points(self) -> int:
        # Fewer distinct points than grasp points would make the grasp points repeat.
        return self.model.config.num_grasp_points

    def _check(self, points, cloud: int) -> np.ndarray:
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise DetectorInputError(
                f"points must have shape (N, 3), got {pts.shape}", "points", cloud=cloud, kind="shape"
            )
        if not np.issubdtype(pts.dtype, np.number):
            raise DetectorInputError(
                f"points must be numeric, got dtype {pts.dtype}", "points", cloud=cloud, kind="float_type"
            )
        bad = ~np.isfinite(pts).all(axis=1)
        if bad.any():
            row = int(np.argmax(bad))
            raise DetectorInputError(
                f"points hold {int(bad.sum())} rows with NaN or infinite values (first: row {row})",
                "points",
                row,
                cloud,
                "finite_number",
            )
        far = (np.abs(pts) > MAX_ABS_COORDINATE).any(axis=1)
        if far.any():
            row = int(np.argmax(far))
            raise DetectorInputError(
                f"coordinates must lie within ±{MAX_ABS_COORDINATE:g} m (row {row} does not)", "points", row, cloud
            )
        if len(pts) < self.min_points:
            raise DetectorInputError(
                f"{len(pts)} points posted; the model needs at least {self.min_points}",
                "points",
                cloud=cloud,
                kind="too_short",
            )
        return pts

    def _check_options(self, top_k, workspace, max_opening, nms_distance, nms_angle_deg) -> None:
        if int(top_k) < 1:
            raise DetectorInputError(f"top_k must be >= 1, got {top_k}", "top_k")
        if workspace is not None:
            check_box(workspace, "workspace_min {} exceeds workspace_max {}", "workspace_min")
        if max_opening is not None:
            if not (np.isfinite(max_opening) and max_opening > 0):
                raise DetectorInputError(
                    f"max_opening must be a positive number of metres, got {max_opening!r}", "max_opening"
                )
            if max_opening > self.gripper.max_opening:
                raise DetectorInputError(
                    f"max_opening {max_opening} m exceeds the model's gripper opening {self.gripper.max_opening} m",
                    "max_opening",
                    kind="less_than_equal",
                )
        if not (nms_distance >= 0 and nms_angle_deg >= 0):
            raise DetectorInputError("nms_distance and nms_angle_deg must be >= 0", "nms_distance")

    def detect(self, points, top_k: int = 10, **options) -> Detection:
        return self.detect_batch([points], top_k, **options)[0]

    def check(
        self,
        clouds,
        top_k: int = 10,
        *,
        up=(0, 0, 1),
        workspace=None,
        max_opening: float | None = None,
        collision_check: bool = False,
        collision_margin: float = 0.0,
        keep_out=(),
        max_collision_tests: int | None = None,
        nms_distance: float = SAME_GRASP_DISTANCE,
        nms_angle_deg: float = SAME_GRASP_ANGLE_DEG,
        camera_position=None,
        occlusion_depth: float = OCCLUSION_DEPTH,
        antipodal_check: bool = False,
        outline_check: bool = False,
        complete_hidden: bool = False,
    ) -> None:
        """Raise DetectorInputError for the first bad argument, exactly as detect_batch would, without
        running the network (a server checks a request before it queues for a worker)."""
        if isinstance(clouds, np.ndarray) and clouds.ndim == 2:
            raise ValueError("detect_batch takes a list of (N, 3) clouds; use detect for one cloud")
        self._check_options(top_k, workspace, max_opening, nms_distance, nms_angle_deg)
        if len(keep_out) > MAX_KEEP_OUT_BOXES:
            raise DetectorInputError(f"at most {MAX_KEEP_OUT_BOXES} keep_out boxes, got {len(keep_out)}", "keep_out")
        for k, box in enumerate(keep_out):
            check_box(box, f"keep_out box {k}: lower corner {{}} exceeds upper corner {{}}", "keep_out")
        if camera_position is not None:
            camera = np.asarray(camera_position, dtype=np.float64)
            if camera.shape != (3,) or not np.all(np.abs(camera) <= MAX_ABS_COORDINATE):
                raise DetectorInputError(
                    f"camera_position must be 3 finite coordinates (m) within ±{MAX_ABS_COORDINATE:g}, "
                    f"got {camera_position!r}",
                    "camera_position",
                )
        if complete_hidden and camera_position is None:
            raise DetectorInputError(
                "complete_hidden guesses what the camera did not see, so it needs camera_position", "complete_hidden"
            )
        if not (np.isfinite(occlusion_depth) and SURFACE_THICKNESS < occlusion_depth <= MAX_OCCLUSION_DEPTH):
            raise DetectorInputError(
                f"occlusion_depth must lie in ({SURFACE_THICKNESS}, {MAX_OCCLUSION_DEPTH}] m, got {occlusion_depth!r}",
                "occlusion_depth",
            )
        if not (np.isfinite(collision_margin) and 0 <= collision_margin <= MAX_COLLISION_MARGIN):
            raise DetectorInputError(
                f"collision_margin must lie in [0, {MAX_COLLISION_MARGIN}] m, got {collision_margin!r}",
                "collision_margin",
            )
        rotation_to_z(up)
        for i, cloud in enumerate(clouds):
            pts = self._check(cloud, i)
            # Points each grasp is tested against: the whole cloud for collisions (keep_out boxes are solids: their
            # test costs per box, not per point).
            n = len(pts) if collision_check else 0
            if max_collision_tests is not None and n * int(top_k) > max_collision_tests:
                raise DetectorInputError(
                    f"collision_check on {n} points with top_k {top_k} needs {n * int(top_k)} point tests, "
                    f"over the limit of "
                    f"{max_collision_tests}; send fewer points or ask for fewer grasps",
                    "top_k",
                    cloud=i,
                    kind="too_costly",
                )

    def detect_batch(
        self,
        clouds,
        top_k: int = 10,
        *,
        up=(0, 0, 1),
        workspace=None,
        max_opening: float | None = None,
        collision_check: bool = False,
        collision_margin: float = 0.0,
        keep_out=(),
        max_collision_tests: int | None = None,
        nms_distance: float = SAME_GRASP_DISTANCE,
        nms_angle_deg: float = SAME_GRASP_ANGLE_DEG,
        camera_position=None,
        occlusion_depth: float = OCCLUSION_DEPTH,
        antipodal_check: bool = False,
        outline_check: bool = False,
        complete_hidden: bool = False,
    ) -> list[Detection]:
        """Grasps for each cloud, best first, in its own frame; one call for all clouds (as fast per cloud
        as single calls: the network takes NETWORK_CHUNK of them per pass).

        workspace: None or (lower corner, upper corner) of an axis-aligned crop box.
        max_opening: drop grasps that need a wider opening (at most the gripper's opening).
        collision_check: drop grasps whose gripper, opened to max_opening (default: the
            gripper's), contains any point of the cloud, the points outside the workspace included.
        collision_margin: grow the gripper's boxes by this (m) in that test: the clearance the caller wants.
        keep_out: (lower corner, upper corner) boxes of fixtures, such as a bin's walls and the table: drop
            grasps whose open hand (fingers, palm and the space between the fingers, at that opening), on its
            straight way in from the pre-grasp pose PRE_GRASP_BACKOFF behind, enters one. The boxes are solids,
            so a finger cannot pass between a sparse cloud's table points; no margin is added (size the boxes
            for the clearance wanted). Independent of the crop (the network may still see them).
        camera_position: where the camera that saw the clouds was (input frame). Drop grasps whose open
            fingers, on their straight way in from the pre-grasp pose, pass through space from
            SURFACE_THICKNESS to occlusion_depth (m) behind the first surface seen along a line of sight
            (model.occlusion): the camera could not see what is there. Its cost is per grasp, not per point.
        antipodal_check: drop grasps where the posted points show a finger landing on a surface that
            leans beyond the fingers' friction cone off the closing axis (model.contact_normals): the
            squeeze would push the object out. Sides the view did not see are not judged. It looks at the
            objects only: the points in the workspace and in no keep_out box (a table or wall point beside
            an object's edge would tilt that edge's normals, and is not where a finger lands).
        outline_check: the antipodal test (on whether or not antipodal_check is) also judging a finger whose
            first contact slides on a seen face, such as a flat object's top: by that face's outline, the side
            under the pad standing square to the face (model.contact_normals.FaceOutlines).
        complete_hidden: with camera_position, drop grasps whose open hand holds a point
            of the guessed unseen side of what lies between and around its fingers: those points mirrored about the
            plane behind them that best agrees with what the camera saw (model.completion), so that a finger does
            not end inside an object's unseen far half. At most MAX_HIDDEN_TESTS grasps per cloud are judged by
            it; the search ends there.
        max_collision_tests: a bound on the point-in-gripper tests per cloud (points × grasps
            checked by collision_check); a cloud whose top_k grasps alone would exceed it is refused,
            and the search for free grasps stops when it is spent.
        Up to top_k grasps come back: exactly top_k whenever that many pass the filters among the
        MAX_SEARCH best candidates (and within max_collision_tests). Bad input raises
        DetectorInputError naming the argument (see `check`).
        """
        self.check(
            clouds,
            top_k,
            up=up,
            workspace=workspace,
            max_opening=max_opening,
            collision_check=collision_check,
            collision_margin=collision_margin,
            keep_out=keep_out,
            max_collision_tests=max_collision_tests,
            nms_distance=nms_distance,
            nms_angle_deg=nms_angle_deg,
            camera_position=camera_position,
            occlusion_depth=occlusion_depth,
            antipodal_check=antipodal_check,
            outline_check=outline_check,
            complete_hidden=complete_hidden,
        )
        top_k = int(top_k)
        rot = rotation_to_z(up)
        checked = [np.asarray(cloud) for cloud in clouds]
        collision_budget = max_collision_tests if collision_check else None
        t0 = time.perf_counter()
        cropped = checked if workspace is None else [pts[in_box(pts, workspace)] for pts in checked]
        fixtures = list(keep_out) or None  # solids the hand may not enter (keep-out boxes)
        objects = cropped  # what the fingers may land on: the antipodal test's points
        antipodal_check = antipodal_check or outline_check
        if keep_out and (antipodal_check or complete_hidden):  # the table and walls are no object to mirror
            objects = [pts[~in_boxes(pts, keep_out)] for pts in cropped]
        runnable = [i for i, pts in enumerate(cropped) if len(pts) >= self.min_points]
        n_in = self.model.config.num_points
        prepared, centres = {}, {}
        for i in runnable:
            pts = cropped[i].astype(np.float64) @ rot.T
            pts = pts[resample_indices(len(pts), n_in, np.random.default_rng(self.seed))]
            centres[i] = pts.mean(0)
            prepared[i] = pts - centres[i]
        t1 = time.perf_counter()
        grasps = {i: Grasps.empty() for i in range(len(clouds))}
        backed_off = dict.fromkeys(range(len(clouds)), 0.0)
        spent = dict.fromkeys(range(len(clouds)), False)
        network_s = collision_s = 0.0
        m = self.model.config.num_grasp_points
        for start in range(0, len(runnable), NETWORK_CHUNK):
            chunk = runnable[start : start + NETWORK_CHUNK]
            t_net = time.perf_counter()
            batch = torch.from_numpy(np.stack([prepared[i] for i in chunk]).astype(np.float32)).to(self.device)
            with torch.inference_mode():
                volume = self.model(batch)
                decoded = decode_volume(volume, batch[:, :m], self.gripper, self.model.config.cos_roll)
                pos, rots, scores = (t.cpu().numpy() for t in decoded)  # .cpu() waits for a GPU to finish
            network_s += time.perf_counter() - t_net
            for b, i in enumerate(chunk):
                cand = Grasps(pos[b], rots[b], self.gripper.max_opening, scores[b])
                # Back to the input frame: x_in = rotᵀ (x_model + centre).
                to_input = (rot.T, rot.T @ centres[i])
                cloud = checked[i] if collision_check else None
                selection = (cand, prepared[i], to_input, cloud, fixtures, top_k, max_opening, collision_budget)
                selection += (nms_distance, nms_angle_deg)
                unseen = hidden = None  # the whole posted cloud occludes, the points outside the workspace too
                if camera_position is not None:
                    unseen = (OcclusionMap(checked[i], camera_position), occlusion_depth)
                    if complete_hidden:
                        hidden = HiddenSides(objects[i], camera_position, unseen[0], up)
                pads = PadCheck(objects[i], outlines=outline_check) if antipodal_check else None
                tests = {"margin": collision_margin, "unseen": unseen, "pads": pads, "hidden": hidden}
                grasps[i], seconds, spent[i] = self._select(*selection, **tests)
                collision_s += seconds
                if collision_check and len(grasps[i]) == 0:
                    grasps[i], seconds, backed_off[i], spent_backing_off = self._backed_off(*selection, **tests)
                    collision_s += seconds
                    spent[i] |= spent_backing_off
        # Every detection of a batch reports the batch's times.
        timings = {
            "preprocess_s": t1 - t0,
            "network_s": network_s,
            "decode_nms_s": time.perf_counter() - t1 - network_s - collision_s,
            "collision_s": collision_s,
        }
        return [
            Detection(
                grasps[i],
                len(checked[i]),
                len(cropped[i]),
                len(cropped[i]) if i in prepared else 0,
                dict(timings),
                backed_off[i],
                spent[i],
            )
            for i in range(len(clouds))
        ]

    def _backed_off(self, cand: Grasps, net_points: np.ndarray, to_input, cloud, fixtures, top_k, *options, **tests):
        """When no candidate's open hand is clear of the cloud: (grasps, seconds, the distance they were moved,
        whether a step's share of the collision budget ran out before one gave top_k).
        The MAX_SEARCH best candidates, moved back along their approach by each of BACKOFF_STEPS in turn, through
        the same selection (each step with BACKOFF_STEP_BUDGET of one more collision budget) with those that no
        longer hold MIN_HELD_POINTS of the network's points between the fingers dropped first; the first step that
        gives any. A flat object on the table is the case: the network centres the hand on it, where the
        fingertips would dip into the table, and a hand raised farther than the table needs holds less of the
        object's side, or, on a thin one, none."""
        max_opening, budget, *nms = options
        ranked = cand[best_first(cand.score, MAX_SEARCH)[0][:MAX_SEARCH]]
        share = None if budget is None else int(budget * BACKOFF_STEP_BUDGET)
        seconds, spent = 0.0, False
        for back in BACKOFF_STEPS:
            moved = Grasps(ranked.position - back * ranked.approach, ranked.rotation, ranked.width, ranked.score)
            kept, t, step_spent = self._select(
                moved,
                net_points,
                to_input,
                cloud,
                fixtures,
                top_k,
                max_opening,
                share,
                *nms,
                min_held=MIN_HELD_POINTS,
                **tests,  # margin, unseen, pads, hidden: as _select takes them
            )
            seconds += t
            spent |= step_spent
            if len(kept):
                return kept, seconds, back, spent
        return Grasps.empty(), seconds, 0.0, spent

    def _select(
        self,
        cand: Grasps,
        net_points: np.ndarray,
        to_input,
        cloud,
        fixtures,
        top_k: int,
        max_opening,
        collision_budget,
        nms_distance,
        nms_angle_deg,
        margin: float = 0.0,
        min_held: int = 0,
        unseen: tuple[OcclusionMap, float] | None = None,
        pads: PadCheck | None = None,
        hidden: HiddenSides | None = None,
    ) -> tuple[Grasps, float, bool]:
        """The first top_k candidates, best first, that pass the filters and survive NMS, in the
        input frame with their widths; the seconds spent on collision tests; and whether the collision
        budget ran out before top_k were found.

        Order: max_opening, and min_held (at least that many of `net_points` between the fingers at full opening),
        drop candidates before NMS (a grasp too wide for the hand, or holding nothing, suppresses
        nothing); NMS; then the tests on the survivors: collision (`cloud` is the whole posted
        cloud, or None for no test), fixtures (`fixtures`: the keep-out boxes the open hand, on its way
        in, may not enter, or None for no test), unseen space (`unseen`: the occlusion map and depth,
        or None for no test), the antipodal test (`pads`, or None) and the guessed unseen side (`hidden`,
        or None). Greedy NMS fed in score order
        keeps exactly what full NMS keeps, so the candidates go through the filters a block at a
        time, and the search stops as soon as top_k pass: no over-fetch factor, no fewer than top_k
        when that many pass among the MAX_SEARCH best, and no work on the candidates after the last
        one needed.
        """
        # Whole arrays first: a reduction per row costs ~1.5 ms for 38,400 candidates, and is only
        # needed to find the bad ones.
        if not all(np.isfinite(a).all() for a in (cand.position, cand.rotation, cand.score)):
            finite = (
                np.isfinite(cand.position).all(1) & np.isfinite(cand.rotation).all((1, 2)) & np.isfinite(cand.score)
            )
            log.warning("dropped %d non-finite grasp candidates from the network", int((~finite).sum()))
            cand = cand[np.flatnonzero(finite)]
        tests = [] if cloud is None else [cloud]  # tests whose cost is per point
        per_grasp = [t for t in (fixtures, unseen, pads, hidden) if t is not None]  # per grasp, not per point
        if max_opening is None and not tests and not per_grasp and not min_held:
            kept = cand[nms_indices(cand.position, cand.rotation, cand.score, nms_distance, nms_angle_deg, top_k)]
            kept.width = required_opening(net_points, kept, self.gripper, WIDTH_MARGIN)
            return kept.transformed(*to_input), 0.0, False
        ranked = cand[best_first(cand.score, MAX_SEARCH)[0][:MAX_SEARCH]]  # a partial sort: as sorted_by_score
        width = np.full(len(ranked), np.nan)
        # Grasps that may be tested: each costs one test per point tested against.
        n_tested = sum(map(len, tests))
        tests_left = len(ranked) if not tests or collision_budget is None else collision_budget // max(1, n_tested)
        opening = max_opening if max_opening is not None else self.gripper.max_opening
        nms = GreedyNMS(nms_distance, nms_angle_deg)
        kept: list[int] = []
        pending = np.zeros(0, dtype=np.int64)  # NMS survivors not yet collision-tested, best first
        collision_s, start, in_input, tested, spent = 0.0, 0, None, 0, False
        hidden_left = MAX_HIDDEN_TESTS  # grasps the guessed-unseen-side test may still judge (its cost bound)
        while len(kept) < top_k and start < len(ranked):
            block = np.arange(start, min(start + SEARCH_BLOCK, len(ranked)))
            start = block[-1] + 1
            if max_opening is not None:
                width[block] = required_opening(net_points, ranked[block], self.gripper, WIDTH_MARGIN)
                block = block[width[block] <= max_opening]
            if min_held:  # the network's points between the open fingers, a block at a time as the search needs
                block = block[held_counts(net_points, ranked[block], self.gripper) >= min_held]
            if not tests and not per_grasp:  # every survivor is kept: the search ends with the top_k-th
                survivors = block[nms.keep(ranked.position[block], ranked.rotation[block], top_k - len(kept))]
                kept.extend(survivors.tolist())
                continue
            pending = np.concatenate([pending, block[nms.keep(ranked.position[block], ranked.rotation[block])]])
            # Test at once as many survivors as may still be needed, judged by the share found free so
            # far (one test costs a few calls whatever its size); all of them once the search ends.
            free_share = max(len(kept) / tested, 0.25) if tested else 1.0
            if len(pending) < (top_k - len(kept)) / free_share and start < len(ranked):
                continue
            todo, pending = pending[:tests_left], pending[tests_left:]
            t0 = time.perf_counter()
            if in_input is None:  # one k-d tree per test, over the points within reach of the ranked candidates
                in_input = ranked.transformed(*to_input)
                region = (in_input.position.min(0), in_input.position.max(0))
                reach = body_reach(self.gripper, opening, margin)
                body = None if cloud is None else CloudIndex(cloud, region, reach)
                hull = hand_hull(self.gripper, opening, PRE_GRASP_BACKOFF)
            hits = np.zeros(len(todo), dtype=bool)
            if body is not None:
                hits |= body.collides(in_input[todo], self.gripper, opening=opening, margin=margin)
            if fixtures is not None:
                hits |= hull_enters_boxes(in_input[todo], fixtures, *hull)
            if unseen is not None:
                hits |= unseen[0].swept_unseen(in_input[todo], unseen[1], self.gripper, opening)
            if pads is not None:
                hits |= pads.misaligned(in_input[todo], self.gripper, opening)
            if hidden is not None:  # tested last, on what the others left: it is the slowest. No margin: the guess
                left = np.flatnonzero(~hits)  # lies a little inside the far side it stands for (model.completion)
                hits[left[hidden_left:]] = True  # beyond its budget a grasp is not judged, so not kept
                left = left[:hidden_left]
                hits[left] = hidden.collides(in_input[todo[left]], self.gripper, opening)
                hidden_left -= len(left)
            collision_s += time.perf_counter() - t0
            tests_left -= len(todo)
            tested += len(todo)
            kept.extend(todo[~hits].tolist())
            if tests_left == 0 or hidden_left == 0:
                # tests_left counts candidates when there is no budget: running out of those is not the budget's doing
                spent = bool(tests) and collision_budget is not None and tests_left == 0 and len(kept) < top_k
                break
        kept = np.asarray(kept[:top_k], dtype=np.int64)
        out = ranked[kept]
        out.width = (
            width[kept] if max_opening is not None else required_opening(net_points, out, self.gripper, WIDTH_MARGIN)
        )
        return out.transformed(*to_input), collision_s, spent
