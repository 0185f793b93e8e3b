"""Request and response bodies of the HTTP API (pydantic), with the frame convention in their docs.

DetectOptions validates the options' types and ranges (query parameters, and through JsonOptions
the JSON bodies' fields); the clouds are parsed by service.parse without building these models,
which describe them for the OpenAPI document. What the values mean (finite points, enough of
them, an ordered workspace box, a non-zero `up`, the model's opening) is Detector's to check.
Limits that depend on the loaded model or on the settings are written into the document by
service.document.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from annotated_types import Len
from pydantic import BaseModel, ConfigDict, Field, field_validator

from model.detector import MAX_ABS_COORDINATE, MAX_COLLISION_MARGIN, MAX_KEEP_OUT_BOXES, MIN_UP_NORM
from model.occlusion import MAX_OCCLUSION_DEPTH, OCCLUSION_DEPTH, SURFACE_THICKNESS

from .scene import TABLE_DISTANCE, TABLE_MAX_TILT_DEG

MAX_TOP_K = 100

FRAME_DOC = (
    "Frames and units. Every position is in metres, in the frame of the posted points: grasps "
    "come back in the same frame as the cloud, nothing is re-centred or re-oriented for the "
    "caller. Grasp frame (the GDN paper's; GPD and graspnetAPI use the same axes): "
    "x axis = approach direction, from the palm towards the object; y axis = closing direction, "
    "the fingers move along ±y; z = x × y. The origin (`position`) is the centre of the closing "
    "region: midway between the fingers, at half the finger depth D (gripper.finger_depth, 0.04 m) "
    "in front of the palm's inner face, so the point a grasp is 'at' lies inside the open hand. "
    "`rotation` is the 3×3 matrix whose columns are x (approach), y (closing) and z, written row "
    "by row; `pose` is the same grasp as a 4×4 transform (rotation and position), row by row; "
    "`quaternion` is the rotation as (x, y, z, w) with w >= 0. GPD: its grasp position is the hand "
    "base (the centre of the palm's inner face), our `hand_base` = position - (D/2) · approach, 20 mm "
    "behind `position`; its approach, binormal and axis are our x, y and z. graspnetAPI: its gripper "
    "puts the palm's inner face 0.02 m (depth_base) behind its translation and the finger tips `depth` "
    "in front, so the same grasp has translation = hand_base + 0.02 · approach (= position for this "
    "gripper), depth = D - 0.02 (0.02 m), height = gripper.finger_height, the same rotation; "
    "format=graspnet adds these 17-float rows [score, width, height, depth, rotation (9, row by row), "
    "translation (3), object_id = -1]. A parallel-jaw grasp is two-fold symmetric about its "
    "approach axis: the grasp rotated by π about x is the same grasp. The network was trained on "
    "gravity-aligned clouds; `up` says which direction in the posted frame points away from "
    "gravity, and the service rotates the cloud for the network and the grasps back."
)

Coordinate = Annotated[
    float, Field(ge=-MAX_ABS_COORDINATE, le=MAX_ABS_COORDINATE, allow_inf_nan=False, description="metres")
]
Vector3 = Annotated[list[Coordinate], Len(3, 3)]
Point = Annotated[list[Coordinate], Len(3, 3)]


class DetectOptions(BaseModel):
    """Options of one detection. For the binary forms of POST /detect they are query parameters."""

    model_config = ConfigDict(extra="forbid")

    top_k: int = Field(10, ge=1, le=MAX_TOP_K, description="Most grasps to return, best first, after NMS.")
    workspace_min: Vector3 = Field(
        [-MAX_ABS_COORDINATE] * 3,
        description="Lower corner (x, y, z) of an axis-aligned crop box in the frame of the points; "
        "points outside the box are dropped before detection (a box holding fewer than the model's "
        "min_points gives no grasps). Must not exceed workspace_max in any coordinate.",
    )
    workspace_max: Vector3 = Field(
        [MAX_ABS_COORDINATE] * 3, description="Upper corner (x, y, z) of the crop box; see workspace_min."
    )
    collision_check: bool = Field(
        False,
        description="Drop grasps whose gripper body (fingers and palm, opened to max_opening) "
        "contains any posted point, including points outside the workspace. Its cost is bounded: "
        "points × top_k may not exceed GDN_MAX_COLLISION_TESTS (default 10,000,000) per request, "
        "shared equally by the clouds of a batch.",
    )
    collision_margin: float = Field(
        0.0,
        ge=0,
        le=MAX_COLLISION_MARGIN,
        allow_inf_nan=False,
        description="With collision_check: grow the gripper's fingers and palm by this (metres) in the test, "
        "for the clearance the robot needs (calibration, depth noise).",
    )
    keep_out: list[Coordinate] = Field(
        [],
        max_length=6 * MAX_KEEP_OUT_BOXES,
        description="Boxes of fixtures the hand may not enter, such as a bin's walls and the table, in the "
        "frame of the points: 6 numbers per box (x, y, z of its lower corner, then of its upper corner; for the "
        "binary forms, repeat the query parameter). Grasps whose open hand (fingers, palm and the space between "
        "the fingers, opened to max_opening) overlaps a box, at the grasp or on its straight way in from the "
        "pre-grasp pose 5 cm behind, are dropped. The boxes are solids: a finger cannot pass between a sparse "
        "cloud's points inside one. No collision_margin is added: make a box as large as the clearance wanted. "
        f"At most {MAX_KEEP_OUT_BOXES} boxes. Independent of the workspace crop: the network may still see the "
        "fixtures. Costs per box, not per point: not counted in collision_check's budget.",
    )
    camera_position: Vector3 | None = Field(
        None,
        description="Where the camera that took the cloud was (x, y, z), in the frame of the points (for the "
        "binary forms, repeat the query parameter 3 times); for a camera-frame cloud, [0, 0, 0]. With it, grasps "
        "whose open fingers, on their straight way in from the pre-grasp pose 5 cm behind, pass through space "
        f"from {SURFACE_THICKNESS * 1000:g} mm to occlusion_depth behind the first surface seen along a line of "
        "sight are dropped: the camera could not see what is there, and in clutter that is where a neighbour "
        "hides. Directions with no posted point are not judged. Default: no such test.",
    )
    occlusion_depth: float = Field(
        OCCLUSION_DEPTH,
        gt=SURFACE_THICKNESS,
        le=MAX_OCCLUSION_DEPTH,
        allow_inf_nan=False,
        description="With camera_position: how far (metres) behind a seen surface the fingers may not pass.",
    )
    antipodal_check: bool = Field(
        False,
        description="Drop grasps where the posted points show a finger landing on a surface that leans more than "
        "the fingers' friction cone (mu 0.5: 26.6°) off the closing axis, such as off-centre on a round body or "
        "on a cone's slope: the squeeze would push the object out of the hand. A finger's side is judged where "
        "the seen surface goes on beyond its contact; sides the view did not see are not. Only the objects' points "
        "are judged: those in the workspace box and in no keep_out box (a table seen beside a thin object would "
        "tilt its edge's normals). Default: no such test.",
    )
    outline_check: bool = Field(
        False,
        description="The antipodal test (as antipodal_check, which it turns on) also judging a finger whose first "
        "contact slides on a seen face, such as a flat object's top: the side under the pad is taken to stand "
        "square to that face, along the face's outline where the pad's strip first meets it (at a corner, the "
        "corner's edge nearer square to the pad). A card or disc closed across a corner or off its centre line "
        "leans past the cone there, and slips out when lifted. Default: no such test.",
    )
    complete_hidden: bool = Field(
        False,
        description="With camera_position: drop grasps whose open hand holds a point of the guessed unseen side of "
        "what it would grasp. For each grasp tested, the points between and around its fingers are mirrored about "
        "the plane behind them that best agrees with what the camera saw (no mirrored point where it saw free "
        "space, or under the objects); the mirrored points it could not have seen stand in for the far side, so "
        "that a finger does not end inside an object's unseen half. Refused without camera_position. Default: "
        "no such test.",
    )
    max_opening: float | None = Field(
        None,
        gt=0,
        description="Widest opening (metres) the caller's gripper allows; grasps that need more are "
        "dropped. At most the model's gripper opening (GET /v2/models/gdn); default: that opening.",
    )
    up: Vector3 = Field(
        [0.0, 0.0, 1.0],
        description=(
            f"Direction opposite to gravity in the frame of the points (any length of at least {MIN_UP_NORM:g})."
        ),
    )
    format: Literal["gdn", "graspnet"] = Field(
        "gdn", description="graspnet: each result also carries `graspnet`, the grasps as graspnetAPI's 17-float rows."
    )
    remove_table: bool = Field(
        False,
        description=f"Scene clouds: find the supporting plane (RANSAC with a fixed seed, its normal within "
        f"{TABLE_MAX_TILT_DEG:g}° of `up`) and drop its points (within {TABLE_DISTANCE * 1000:g} mm) and those "
        "below it before detection. The collision check then no longer sees the table either. A cloud left "
        "with fewer than min_points points is refused (422).",
    )
    voxel_size: float | None = Field(
        None,
        gt=0,
        le=1.0,
        description="Scene clouds: downsample to one point per voxel of this edge (metres), the mean of its "
        "points, as Open3D's voxel_down_sample; after remove_table. Default: no downsampling. A cloud left "
        "with fewer than min_points points is refused (422).",
    )

    @field_validator("keep_out")
    @classmethod
    def _whole_boxes(cls, value):
        if len(value) % 6:
            raise ValueError(f"keep_out holds 6 numbers per box (lower corner, upper corner); got {len(value)}")
        return value

    @property
    def keep_out_boxes(self) -> list[tuple[list[float], list[float]]]:
        v = self.keep_out
        return [(v[k : k + 3], v[k + 3 : k + 6]) for k in range(0, len(v), 6)]


class QueryOptions(DetectOptions):
    """The query parameters of POST /detect: the options, and for a depth image its camera."""

    fx: float | None = Field(None, gt=0, description="Depth images: focal length along the image's columns, pixels.")
    fy: float | None = Field(None, gt=0, description="Depth images: focal length along the image's rows, pixels.")
    cx: float | None = Field(None, description="Depth images: principal point, column (pixels; the first column is 0).")
    cy: float | None = Field(None, description="Depth images: principal point, row (pixels; the first row is 0).")
    depth_scale: float = Field(
        0.001, gt=0, description="16-bit PNG depth images: metres per unit (0.001: millimetres)."
    )
    camera_pose: Annotated[list[Coordinate], Len(16, 16)] | None = Field(
        None,
        description="Depth images: the camera's pose in the frame the points should come back in, a 4×4 rigid "
        "transform (camera to that frame) as 16 numbers row by row (repeat the parameter 16 times). Default: "
        "the camera frame (x right, y down, z forward).",
    )

    @property
    def intrinsics(self) -> dict[str, float | None]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}


class JsonOptions(DetectOptions):
    """JSON bodies are validated strictly (a string is never a number), except that an integral
    float counts as an integer, as JSON Schema says."""

    model_config = ConfigDict(extra="forbid", strict=True)

    @field_validator("top_k", mode="before")
    @classmethod
    def _integral_float(cls, value):
        return int(value) if isinstance(value, float) and value.is_integer() else value


class DetectRequest(JsonOptions):
    """One point cloud and its options (application/json form of POST /detect)."""

    points: list[Point] = Field(description="The cloud: N points (x, y, z) in metres.")


class BatchRequest(JsonOptions):
    """Several clouds with shared options, run through the network in one pass."""

    clouds: list[list[Point]] = Field(min_length=1, description="Clouds, each N_i points (x, y, z) in metres.")


class Grasp(BaseModel):
    position: list[float] = Field(description="Centre of the closing region (x, y, z), metres, frame of the points.")
    rotation: list[list[float]] = Field(
        description="3×3 rotation, rows of the matrix; its columns are approach (x), closing (y) and x × y."
    )
    quaternion: list[float] = Field(description="The rotation as a unit quaternion (x, y, z, w), w >= 0.")
    approach: list[float] = Field(description="Unit approach direction (first column of rotation).")
    closing: list[float] = Field(description="Unit closing direction (second column of rotation).")
    pose: list[list[float]] = Field(
        description="4×4 homogeneous transform, rows of the matrix: the grasp frame in the frame of the points "
        "(rotation and position)."
    )
    hand_base: list[float] = Field(
        description=(
            "GPD's grasp position: the centre of the palm's inner face, position - (finger_depth / 2) · approach."
        )
    )
    width: float = Field(description="Opening the grasp needs, metres.")
    score: float = Field(description="Confidence; grasps are sorted by it, best first.")


class Timings(BaseModel):
    parse_s: float = Field(description="Reading and validating the request body.")
    queue_s: float = Field(description="Waiting for a free inference slot.")
    preprocess_s: float = Field(description="Model preprocessing: gravity alignment, resampling, centring.")
    network_s: float = Field(description="The network's forward pass (one pass for all clouds of a batch).")
    decode_nms_s: float = Field(description="Decoding the coarse-to-fine volume, the opening filter, NMS and widths.")
    collision_s: float = Field(description="Gripper collision check against the cloud (0 when off).")
    total_s: float = Field(description="Wall time of the request inside the service.")


class CloudWarning(BaseModel):
    code: Literal["millimetres", "planar", "up_tilted", "up_reversed", "backed_off", "collision_budget_spent"] = Field(
        description="millimetres: the cloud is over 20 m across (coordinates must be metres). planar: the cloud "
        "is a surface under 2 mm thick with no object on it. up_tilted: the largest plane (at least 20% of the "
        "points, judged only when it looks like a table: it spans the cloud, and the points off it lie on one side "
        "and within its extent) is more than 30° from perpendicular to `up`, e.g. a camera-frame cloud posted "
        "without `up`. up_reversed: the points off that plane lie below it along `up`. backed_off: with "
        "collision_check no candidate was free, so the grasps are candidates moved back along their approach "
        "(by 5 mm, 1, 2 or 3 cm, the first that gives any) that still hold points between the fingers: a flat object "
        "on a table, which the object then sits less deep in. collision_budget_spent: the collision check's "
        "budget (GDN_MAX_COLLISION_TESTS, posted points x grasps tested) ran out before top_k free grasps were "
        "found: fewer came back, or backed-off ones, where more may be free."
    )
    message: str = Field(description="What was seen and what to change.")


class CloudResult(BaseModel):
    points_received: int = Field(
        description="Points posted (for a depth image: its pixels with depth; PCD: its points without NaN), "
        "after remove_table and voxel_size when they are given."
    )
    points_in_workspace: int = Field(description="Points inside the workspace box.")
    points_used: int = Field(
        description="Points given to the network (those in the workspace; the network resamples them "
        "to its input size, config.num_points); 0 when the workspace held fewer than min_points, "
        "and then no grasps come back."
    )
    grasps: list[Grasp] = Field(description="Grasps in the frame of the posted points, best first.")
    graspnet: list[Annotated[list[float], Len(17, 17)]] | None = Field(
        None,
        description="With format=graspnet: the grasps, in the same order, as graspnetAPI GraspGroup rows [score, "
        "width, height, depth, rotation (9, row by row), translation (3), object_id = -1] (see the API description).",
    )
    warnings: list[CloudWarning] = Field(
        description="What the cloud's shape says is likely wrong with how it was posted (empty when nothing "
        "is): the grasps are still those of the posted cloud. A cloud of identical or collinear points is "
        "refused instead (422, type `degenerate`)."
    )


class DetectResponse(CloudResult):
    model: str
    checkpoint_hash: str = Field(description="sha256 of the checkpoint's weights file.")
    timings: Timings


class BatchResponse(BaseModel):
    model: str
    checkpoint_hash: str = Field(description="sha256 of the checkpoint's weights file.")
    results: list[CloudResult] = Field(description="One result per posted cloud, in order.")
    timings: Timings = Field(description="For the whole batch; network_s is the one shared pass.")


class ErrorItem(BaseModel):
    loc: list[str | int] = Field(description="Where the problem is, e.g. ['body', 'points', 3, 1].")
    msg: str
    type: str


class ErrorResponse(BaseModel):
    detail: str = Field(description="What is wrong, in words.")
    errors: list[ErrorItem] = Field([], description="Individual problems (the first few).")
    request_id: str


class Liveness(BaseModel):
    live: bool


class Readiness(BaseModel):
    ready: bool


class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class ModelMetadata(BaseModel):
    """Open Inference Protocol model metadata, plus what a GDN user needs to trust the grasps."""

    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]
    checkpoint_hash: str
    min_points: int
    max_points: int
    config: dict[str, Any] = Field(description="The checkpoint's configuration, including the C2F grid.")
    grid: dict[str, Any] = Field(description="The coarse-to-fine grid: approach intervals and their count.")
    gripper: dict[str, float] = Field(description="Gripper spec (metres), see model.gripper.GripperSpec.")
    model_card: dict[str, Any] = Field(description="The checkpoint's model card, with its metrics.")
