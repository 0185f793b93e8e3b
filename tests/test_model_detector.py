"""The Detector (docs/contracts.md): frames, determinism, batching, bad input, checkpoints."""

import numpy as np
import pytest
import torch
from conftest import (
    PLATE_THICKNESS,
    card_scene,
    hand_enters_keep_out,
    lying_cylinder_scene,
    plate_scene,
    standing_cylinder_scene,
    thin_rod_scene,
)

from model.checkpoint import WEIGHTS, load_checkpoint, save_checkpoint
from model.completion import HiddenSides
from model.contact_normals import PadCheck
from model.detector import (
    CheckpointError,
    Detection,
    Detector,
    DetectorInputError,
    DeviceError,
    rotation_to_z,
)
from model.geometry import Grasps, rotation_distance
from model.gripper import DEFAULT_GRIPPER, closing_region_mask, gripper_collides, hand_corners
from model.network import GDN, knn, knn_dense, knn_kdtree, named_config
from model.occlusion import OcclusionMap


@pytest.fixture(scope="module")
def detector():
    torch.manual_seed(0)
    model = GDN(named_config("tiny"))
    # Random but non-trivial batch-norm statistics, as after training.
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 2.0)
    return Detector(model, DEFAULT_GRIPPER, {"name": "test"}, "x" * 64)


def cloud(n=300, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)) * [0.03, 0.05, 0.04] + [0.0, 0.0, 0.05]).astype(np.float32)


def assert_same_grasps(a, b, atol=1e-3):
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(a.position, b.position, atol=atol)
    assert np.max(rotation_distance(a.rotation, b.rotation, symmetric=True)) < 1e-3
    np.testing.assert_allclose(a.score, b.score, atol=1e-5)


def test_translated_cloud_gives_translated_grasps(detector):
    pts = cloud()
    shift = np.array([0.4, -0.25, 0.6])
    a = detector.detect(pts, top_k=10)
    b = detector.detect(pts + shift, top_k=10)
    assert isinstance(a, Detection) and a.points_used == len(pts)
    moved = a.grasps.transformed(np.eye(3), shift)
    assert_same_grasps(b.grasps, moved, atol=1e-3)  # within 1 mm
    np.testing.assert_allclose(b.grasps.width, a.grasps.width, atol=1e-3)


def test_up_alignment_is_undone_on_output(detector):
    pts = cloud(seed=1)
    R = rotation_to_z([0.3, -0.5, 0.8]).T  # some rotation; the camera frame has up = R @ z
    a = detector.detect(pts)
    b = detector.detect(pts @ R.T, up=R @ [0, 0, 1])
    assert_same_grasps(b.grasps, a.grasps.transformed(R, np.zeros(3)), atol=1e-4)


def test_deterministic_batch_equals_single_and_scores_sorted(detector):
    clouds = [cloud(seed=s, n=n) for s, n in ((2, 300), (3, 100), (4, 900))]
    batch = detector.detect_batch(clouds, top_k=5)
    for c, d in zip(clouds, batch):
        single = detector.detect(c, top_k=5)
        assert_same_grasps(single.grasps, d.grasps, atol=1e-6)
        assert len(d.grasps) <= 5 and np.all(np.diff(d.grasps.score) <= 0)
        assert np.all(d.grasps.width <= DEFAULT_GRIPPER.max_opening + 1e-12)
        assert set(d.timings) == {"preprocess_s", "network_s", "decode_nms_s", "collision_s"}


def test_max_opening_filters_wide_grasps(detector):
    d = detector.detect(cloud(seed=5), top_k=10, max_opening=0.03)
    assert len(d.grasps) == 10, "top_k grasps must come back when that many fit"
    assert np.all(d.grasps.width <= 0.03)
    assert detector.detect(cloud(seed=5), top_k=10).grasps.width.max() > 0.03, "the limit should drop some grasps"


def test_workspace_crops_before_detection_and_counts_the_points(detector):
    pts = np.concatenate([cloud(seed=6), cloud(seed=7) + [1.0, 0, 0]])  # a second object 1 m away
    box = ([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    d = detector.detect(pts, top_k=5, workspace=box)
    alone = detector.detect(cloud(seed=6), top_k=5)
    assert (d.points_received, d.points_in_workspace, d.points_used) == (600, 300, 300)
    assert_same_grasps(d.grasps, alone.grasps, atol=1e-9)
    empty = detector.detect(pts, top_k=5, workspace=([5, 5, 5], [6, 6, 6]))
    assert len(empty.grasps) == 0 and (empty.points_in_workspace, empty.points_used) == (0, 0)


def test_collision_check_returns_top_k_free_grasps_where_an_over_fetch_fell_short(detector):
    # A wall of points in front of the cloud hits most grasps: a 4x over-fetch comes back short.
    pts = cloud(seed=8)
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-0.1, 0.1, 3000), rng.uniform(-0.1, 0.1, 3000), rng.uniform(0.0, 0.12, 3000)])
    scene = np.concatenate([pts, wall])
    top_k = 10
    free = detector.detect(scene, top_k=top_k, collision_check=True, workspace=([-0.2] * 3, [0.2] * 3))
    ranked = detector.detect(scene, top_k=4 * top_k, workspace=([-0.2] * 3, [0.2] * 3)).grasps
    hits = gripper_collides(scene, ranked, DEFAULT_GRIPPER)
    assert (~hits).sum() < top_k, "the scene should defeat a 4x over-fetch"
    assert len(free.grasps) == top_k and not gripper_collides(scene, free.grasps, DEFAULT_GRIPPER).any()
    np.testing.assert_allclose(free.grasps.position[: (~hits).sum()], ranked[np.flatnonzero(~hits)].position)
    assert free.timings["collision_s"] > 0


def test_collision_margin_keeps_that_clearance(detector):
    pts = cloud(seed=8)
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-0.1, 0.1, 3000), rng.uniform(-0.1, 0.1, 3000), rng.uniform(0.0, 0.12, 3000)])
    scene = np.concatenate([pts, wall])
    box = ([-0.2] * 3, [0.2] * 3)
    plain = detector.detect(scene, top_k=10, collision_check=True, workspace=box).grasps
    kept = detector.detect(scene, top_k=10, collision_check=True, collision_margin=0.005, workspace=box).grasps
    assert gripper_collides(scene, plain, DEFAULT_GRIPPER, margin=0.005).any(), "the margin should matter here"
    assert len(kept) > 0 and not gripper_collides(scene, kept, DEFAULT_GRIPPER, margin=0.005).any()
    for bad in (-0.001, 0.06, float("nan")):
        with pytest.raises(DetectorInputError, match="collision_margin"):
            detector.detect(scene, top_k=10, collision_check=True, collision_margin=bad)


def test_collision_check_cost_is_bounded(detector):
    pts = cloud(seed=9, n=500)
    with pytest.raises(DetectorInputError, match="point tests") as refused:
        detector.detect(pts, top_k=10, collision_check=True, max_collision_tests=4999)
    assert refused.value.field == "top_k"
    d = detector.detect(pts, top_k=10, collision_check=True, max_collision_tests=5000)  # room for exactly 10 tests
    assert len(d.grasps) <= 10
    assert len(detector.detect(pts, top_k=10, max_collision_tests=1).grasps) == 10  # no collision check, no cost
    # A search cut short by the budget says so; one that found top_k, or that tested all it could, does not.
    unbounded = detector.detect(pts, top_k=10, collision_check=True, collision_margin=0.01)
    assert 0 < len(unbounded.grasps) and not unbounded.budget_spent
    ranked = detector.detect(pts, top_k=400).grasps
    free = ~gripper_collides(pts, ranked, margin=0.01)
    assert not free[:10].all(), "some of the best candidates should collide"
    tight = detector.detect(pts, top_k=10, collision_check=True, collision_margin=0.01, max_collision_tests=5000)
    assert len(tight.grasps) < 10 and tight.budget_spent
    assert not d.budget_spent if len(d.grasps) == 10 else d.budget_spent


def test_keep_out_boxes_drop_exactly_the_grasps_whose_open_hand_enters_one(detector):
    # A wall beside the object, in a keep-out box but inside the crop: the network sees it, the hand may not
    # enter it, neither where it stands nor on its way in.
    pts = cloud(seed=10)
    rng = np.random.default_rng(1)
    wall = np.column_stack([rng.uniform(0.045, 0.055, 2000), rng.uniform(-0.1, 0.1, 2000), rng.uniform(0, 0.1, 2000)])
    scene = np.concatenate([pts, wall])
    crop = ([-0.2] * 3, [0.2] * 3)
    keep_out = [([0.044, -0.2, -0.2], [0.056, 0.2, 0.2]), ([5.0] * 3, [6.0] * 3)]  # the wall, and a box far away
    top_k = 5
    clear = detector.detect(scene, top_k=top_k, workspace=crop, keep_out=keep_out)
    ranked = detector.detect(scene, top_k=400, workspace=crop).grasps
    enters = hand_enters_keep_out(ranked, keep_out)
    assert enters[: np.flatnonzero(~enters)[top_k - 1]].any(), "some better grasps should reach into the wall"
    fixtures = scene[(scene[:, 0] >= 0.044) & (scene[:, 0] <= 0.056)]
    assert (enters & ~closing_region_mask(fixtures, ranked).any(1)).any(), "and some without one between the fingers"
    np.testing.assert_allclose(clear.grasps.position, ranked[np.flatnonzero(~enters)[:top_k]].position, atol=1e-9)
    assert clear.points_in_workspace == len(scene), "keep-out boxes crop nothing"
    # Solids cost per box, not per point: keep_out alone is never refused for cost.
    cheap = detector.detect(scene, top_k=top_k, workspace=crop, keep_out=keep_out, max_collision_tests=1)
    np.testing.assert_array_equal(cheap.grasps.position, clear.grasps.position)
    with pytest.raises(DetectorInputError, match="collision_check on"):
        detector.detect(
            scene,
            top_k=top_k,
            workspace=crop,
            collision_check=True,
            keep_out=keep_out,
            max_collision_tests=len(scene) * top_k - 1,
        )
    with pytest.raises(DetectorInputError, match=r"keep_out box 0: lower corner .* exceeds upper corner") as bad:
        detector.detect(scene, top_k=top_k, keep_out=[(keep_out[0][1], keep_out[0][0])])
    assert bad.value.field == "keep_out"


def test_a_finger_cannot_pass_between_a_sparse_tables_points_into_a_keep_out_box(detector):
    """Table points every 25 mm, none under the fingers of a top-down grasp whose fingertips stand 5 mm below the
    table top: the points let it through; the table's keep-out box, a solid, does not, and the backoff raises
    the hand until it is clear of the box."""
    rng = np.random.default_rng(2)
    block = rng.uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.03], (3000, 3))
    block[:, 0] = np.where(rng.random(3000) < 0.5, np.sign(block[:, 0]) * 0.02, block[:, 0])  # its two sides
    grid = np.arange(-0.1375, 0.14, 0.025)
    table = np.stack(np.meshgrid(grid, grid, [0.0], indexing="ij"), -1).reshape(-1, 3)
    table = table[(np.abs(table[:, 0]) > 0.02) | (np.abs(table[:, 1]) > 0.02)]
    scene = np.concatenate([block, table])
    approach, closing = np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])
    rotation = np.stack([approach, closing, np.cross(approach, closing)], axis=1)
    dip = 0.005
    cand = Grasps(np.array([[0.0, 0.0, DEFAULT_GRIPPER.finger_depth / 2 - dip]]), rotation[None], 0.0986, 1.0)
    identity, nms = (np.eye(3), np.zeros(3)), (0.02, 5.0)
    through, *_ = detector._select(cand, scene, identity, scene, None, 1, None, None, *nms)
    assert len(through) == 1, "no table point lies in the fingers: the points alone let the fingertips into it"
    table_box = [(np.array([-0.15, -0.15, -1.0]), np.array([0.15, 0.15, 0.0]))]
    kept, *_ = detector._select(cand, scene, identity, scene, table_box, 1, None, None, *nms)
    assert len(kept) == 0
    raised, _, back, _ = detector._backed_off(cand, scene, identity, scene, table_box, 1, None, None, *nms)
    assert len(raised) == 1 and back > dip
    assert hand_corners(raised)[0, :, 2].min() > 0, "the whole hand stays above the table top"


def test_camera_position_drops_exactly_the_grasps_whose_fingers_sweep_just_behind_what_the_camera_saw(detector):
    # The object seen from one side, and a wall behind it: much of the space around it is just behind a surface.
    pts = cloud(seed=10)
    rng = np.random.default_rng(2)
    wall = np.column_stack([rng.uniform(-0.06, -0.05, 3000), rng.uniform(-0.1, 0.1, 3000), rng.uniform(0, 0.1, 3000)])
    scene = np.concatenate([pts, wall])
    camera = np.array([0.6, 0.1, 0.4])
    top_k = 5
    ranked = detector.detect(scene, top_k=400).grasps
    unseen = OcclusionMap(scene, camera).swept_unseen(ranked)
    assert unseen[: np.flatnonzero(~unseen)[top_k - 1]].any(), "some of the best grasps should sweep unseen space"
    clear = detector.detect(scene, top_k=top_k, camera_position=camera)
    np.testing.assert_allclose(clear.grasps.position, ranked[np.flatnonzero(~unseen)[:top_k]].position, atol=1e-9)
    # A deeper band drops more; the camera and the band are checked by name.
    deeper = OcclusionMap(scene, camera).swept_unseen(ranked, depth=0.08)
    assert deeper.sum() > unseen.sum()
    with pytest.raises(DetectorInputError, match="camera_position must be 3 finite coordinates") as bad:
        detector.detect(scene, camera_position=[0.0, 0.0])
    assert bad.value.field == "camera_position"
    with pytest.raises(DetectorInputError, match="occlusion_depth must lie in") as bad:
        detector.detect(scene, camera_position=camera, occlusion_depth=0.0)
    assert bad.value.field == "occlusion_depth"


def test_complete_hidden_drops_exactly_the_grasps_whose_hand_holds_the_guessed_far_side(detector, monkeypatch):
    camera = np.array([0.5, 0.1, 0.45])
    scene, seen, _ = standing_cylinder_scene(camera)
    crop = {"workspace": ([-0.15, -0.15, 0.002], [0.15, 0.15, 0.3]), "collision_check": True}
    ranked = detector.detect(scene, top_k=400, camera_position=camera, **crop).grasps
    inside = HiddenSides(seen, camera, OcclusionMap(scene, camera)).collides(ranked)
    top_k = int(np.flatnonzero(inside)[0]) + 5  # far enough down the ranking that some are dropped
    checked = detector.detect(scene, top_k=top_k, camera_position=camera, complete_hidden=True, **crop)
    np.testing.assert_allclose(checked.grasps.position, ranked[np.flatnonzero(~inside)[:top_k]].position, atol=1e-9)
    # Its cost is bounded: past MAX_HIDDEN_TESTS grasps judged, the search ends with what was kept.
    monkeypatch.setattr("model.detector.MAX_HIDDEN_TESTS", top_k)
    bounded = detector.detect(scene, top_k=top_k, camera_position=camera, complete_hidden=True, **crop)
    judged = ranked[:top_k]
    np.testing.assert_allclose(bounded.grasps.position, judged[~inside[:top_k]].position, atol=1e-9)
    with pytest.raises(DetectorInputError, match="complete_hidden .* needs camera_position") as bad:
        detector.detect(scene, complete_hidden=True)
    assert bad.value.field == "complete_hidden"


def test_antipodal_check_drops_exactly_the_grasps_whose_fingers_land_on_a_seen_slope(detector):
    scene = lying_cylinder_scene()
    ranked = detector.detect(scene, top_k=400).grasps
    misaligned = PadCheck(scene).misaligned(ranked)
    top_k = int(np.flatnonzero(misaligned)[0]) + 5  # far enough down the ranking that some are dropped
    checked = detector.detect(scene, top_k=top_k, antipodal_check=True)
    np.testing.assert_allclose(checked.grasps.position, ranked[np.flatnonzero(~misaligned)[:top_k]].position, atol=1e-9)


def test_antipodal_check_judges_the_objects_not_the_table(detector):
    # Cropped above the table, or with the table as a keep-out box, the test sees the rod's points only: the
    # table's would tilt the rod's edge normals and judge sides by what lies beyond on the table
    # (test_contact_normals).
    scene, rod = thin_rod_scene()
    crop = {"workspace": ([-0.15, -0.15, 0.002], [0.15, 0.15, 0.3])}
    table = {"keep_out": [([-0.15, -0.15, -1.0], [0.15, 0.15, 0.002])]}
    for options in (crop, table):
        ranked = detector.detect(scene, top_k=400, **options).grasps
        misaligned = PadCheck(rod).misaligned(ranked)
        if options is crop:
            assert (misaligned != PadCheck(scene).misaligned(ranked)).any(), "the scene should tell the two apart"
        top_k = int(np.flatnonzero(misaligned)[0]) + 5
        checked = detector.detect(scene, top_k=top_k, antipodal_check=True, **options).grasps
        np.testing.assert_allclose(checked.position, ranked[np.flatnonzero(~misaligned)[:top_k]].position, atol=1e-9)


def test_outline_check_drops_exactly_the_grasps_whose_pads_meet_a_seen_faces_outline_askew(detector):
    # A card seen from above, cropped above the table: the sides its points leave unjudged, its top face's
    # outline judges.
    scene, card = card_scene()
    crop = {"workspace": ([-0.15, -0.15, 0.002], [0.15, 0.15, 0.3])}
    ranked = detector.detect(scene, top_k=400, **crop).grasps
    misaligned = PadCheck(card, outlines=True).misaligned(ranked)
    plain = PadCheck(card).misaligned(ranked)
    assert (misaligned >= plain).all() and (misaligned & ~plain).any(), "the outlines judge more sides, no fewer"
    top_k = int(np.flatnonzero(misaligned)[0]) + 5  # far enough down the ranking that some are dropped
    for options in ({"outline_check": True}, {"outline_check": True, "antipodal_check": True}):
        checked = detector.detect(scene, top_k=top_k, **crop, **options).grasps
        np.testing.assert_allclose(checked.position, ranked[np.flatnonzero(~misaligned)[:top_k]].position, atol=1e-9)


@pytest.mark.parametrize(
    "points, match",
    [
        (np.zeros((100, 2)), "shape"),
        (np.full((100, 3), np.nan), "NaN or infinite"),
        (np.zeros((3, 3)), "at least"),
    ],
)
def test_bad_input_raises_clear_errors(detector, points, match):
    with pytest.raises(ValueError, match=match):
        detector.detect(points)


def test_bad_parameters_raise(detector):
    with pytest.raises(DetectorInputError, match="up"):
        detector.detect(cloud(), up=(0, 0, 0))
    with pytest.raises(DetectorInputError, match="top_k"):
        detector.detect(cloud(), top_k=0)
    with pytest.raises(DetectorInputError, match="exceeds workspace_max"):
        detector.detect(cloud(), workspace=([0, 0, 1], [1, 1, 0]))
    with pytest.raises(DetectorInputError, match="exceeds the model's gripper opening"):
        detector.detect(cloud(), max_opening=DEFAULT_GRIPPER.max_opening + 0.01)
    with pytest.raises(DetectorInputError, match="within ±1000 m") as far:
        detector.detect(np.vstack([cloud(), [[0, 0, 5000.0]]]))
    assert far.value.row == 300


def test_checkpoint_round_trip(tmp_path, detector):
    card = {"name": "round-trip", "steps": 3}
    save_checkpoint(tmp_path / "ckpt", detector.model, DEFAULT_GRIPPER, card)
    model, gripper, loaded_card, sha = load_checkpoint(tmp_path / "ckpt")
    assert model.config == detector.model.config and gripper == DEFAULT_GRIPPER
    assert loaded_card["name"] == "round-trip" and loaded_card["weights_sha256"] == sha
    for (k, v), (k2, v2) in zip(detector.model.state_dict().items(), model.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    again = Detector.load(tmp_path / "ckpt")
    assert again.checkpoint_hash == sha and again.name == "round-trip" and again.config == detector.config
    assert_same_grasps(again.detect(cloud()).grasps, detector.detect(cloud()).grasps, atol=1e-7)
    assert (tmp_path / "ckpt" / "model_card.md").read_text().startswith("# Model card: round-trip")


def test_load_rejects_a_folder_without_weights(tmp_path):
    with pytest.raises(CheckpointError, match="model.safetensors"):
        Detector.load(tmp_path)


def test_load_names_the_file_of_unreadable_weights(tmp_path, detector):
    save_checkpoint(tmp_path, detector.model, DEFAULT_GRIPPER, {"name": "garbage"})
    (tmp_path / WEIGHTS).write_bytes(b"\xff" * 8 + b"not safetensors")  # a header length of 2^64 - 1
    with pytest.raises(CheckpointError, match=f"{tmp_path}.*expected {WEIGHTS} in safetensors format"):
        Detector.load(tmp_path)


def test_load_refuses_nan_weights(tmp_path, detector):
    model = GDN(named_config("tiny"))
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    save_checkpoint(tmp_path, model, DEFAULT_GRIPPER, {"name": "nan"})
    with pytest.raises(CheckpointError, match=f"{tmp_path / WEIGHTS}: tensor .* NaN or infinite"):
        Detector.load(tmp_path)


def test_grasp_records_round_trip(detector):
    grasps = detector.detect(cloud(), top_k=5).grasps
    records = grasps.to_records()
    assert set(records[0]) == set(Grasps.RECORD_KEYS)
    back = Grasps.from_records(records)
    for name in ("position", "rotation", "width", "score"):
        np.testing.assert_array_equal(getattr(back, name), getattr(grasps, name))
    assert len(Grasps.from_records([])) == 0


def test_inference_max_equals_the_training_path():
    # Inference takes the plain max over neighbours; training gathers the winners so the backward
    # stays small. Both must give the same network output.
    torch.manual_seed(0)
    model = GDN(named_config("tiny")).eval()
    x = torch.randn(2, 256, 3) * 0.05
    with torch.no_grad():
        fast = model(x)
    slow = model(x.clone().requires_grad_(True))
    assert torch.allclose(fast, slow, atol=1e-6)


def test_kdtree_neighbours_are_the_dense_search_neighbours():
    # CPU inference and training use the k-d tree, a GPU the dense distance top-k: the same sets.
    gen = torch.Generator().manual_seed(3)
    source = torch.rand(2, 500, 3, generator=gen) * 0.1
    query = source[:, :120]
    for k in (1, 10, 20, 600):  # 600 > S: every point is a neighbour
        tree, dense = knn_kdtree(query, source, min(k, 500)), knn_dense(query, source, min(k, 500))
        assert tree.shape == dense.shape == (2, 120, min(k, 500)) and tree.dtype == dense.dtype == torch.int64
        assert torch.equal(tree.sort(-1).values, dense.sort(-1).values)
    assert knn(query, source, 600).shape == (2, 120, 500)


@pytest.mark.parametrize("field", ["position", "rotation", "score"])
def test_non_finite_candidates_are_dropped_before_selection(detector, field, caplog):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(6)
    n = 300
    net_points = rng.normal(0, 0.05, (2048, 3))
    cand = Grasps(rng.normal(0, 0.05, (n, 3)), Rotation.random(n, random_state=6).as_matrix(), 0.08, rng.random(n))
    broken = cand[np.arange(n)]
    bad = [3, 50, 299]
    getattr(broken, field)[bad] = np.inf if field == "score" else np.nan
    frame = (np.eye(3), np.zeros(3))
    for cloud, max_opening in ((None, None), (net_points, 0.06)):
        got, *_ = detector._select(broken, net_points, frame, cloud, None, 20, max_opening, None, 0.02, 30.0)
        expected, *_ = detector._select(
            cand[np.setdiff1d(np.arange(n), bad)], net_points, frame, cloud, None, 20, max_opening, None, 0.02, 30.0
        )
        assert len(got) == len(expected) > 0
        for key in ("position", "rotation", "width", "score"):
            np.testing.assert_array_equal(getattr(got, key), getattr(expected, key))
    assert "dropped 3 non-finite grasp candidates" in caplog.text


def test_prefix_neighbours_give_the_graphs_a_fresh_search_gives():
    """GDN.forward reuses neighbour searches (PrefixNeighbours): every graph it hands out holds the
    neighbours a search of its own finds, also where a reused wider search has ties at the k-th
    distance (a grid: those rows are searched again, and are exactly the fresh search's rows)."""
    from model.network import PrefixNeighbours

    gen = torch.Generator().manual_seed(4)
    grid = torch.stack(torch.meshgrid(*[torch.arange(8.0)] * 3, indexing="ij"), -1).reshape(1, -1, 3)
    grid = grid[:, torch.randperm(grid.shape[1], generator=gen)] * 0.125  # exact: equal distances tie
    calls = ((256, 512, 8), (128, 512, 4), (128, 256, 8), (128, 128, 8), (64, 128, 8), (64, 64, 8), (16, 64, 8))
    for cloud in (torch.rand(2, 512, 3, generator=gen) * 0.1, grid):
        neighbours = PrefixNeighbours(cloud)
        # Graphs as GDN.forward asks for them (a block's first layer looks one level up, the others
        # within it; the grasp points pool from the last level), and a narrower k over the input.
        for q, s, k in calls:
            fresh = knn(cloud[:, :q], cloud[:, :s], k)
            got = neighbours(q, s, k)
            assert got.shape == fresh.shape
            assert torch.equal(got.sort(-1).values, fresh.sort(-1).values), (q, s, k)
        if cloud is not grid:
            assert sum(map(len, neighbours.found.values())) == 4, "3 of the 7 graphs are parts of earlier ones"
    ties = PrefixNeighbours(grid)
    ties(512, 512, 20)
    narrowed, fresh = ties(256, 512, 6), knn(grid[:, :256], grid, 6)
    dist = knn(grid, grid, 20, distances=True)[1][0, :256]
    tied = torch.from_numpy(dist[:, 5] == dist[:, 6])
    assert 0 < tied.sum() < 256, "the grid has rows with and rows without a tie at the 6th distance"
    assert torch.equal(narrowed[0, tied], fresh[0, tied]), "rows with a tie: searched again"
    assert torch.equal(narrowed.sort(-1).values, fresh.sort(-1).values)
    assert len(ties.found[512]) == 1, "no search of all the rows"


def test_forward_with_reused_neighbours_equals_fresh_searches(monkeypatch):
    from model import network

    torch.manual_seed(0)
    model = GDN(named_config("tiny")).eval()
    x = torch.randn(2, 256, 3) * 0.05
    with torch.inference_mode():
        reused = model(x)
        monkeypatch.setattr(
            network.PrefixNeighbours, "__call__", lambda self, q, s, k: knn(self.points[:, :q], self.points[:, :s], k)
        )
        fresh = model(x)
    assert torch.equal(reused, fresh)


@pytest.mark.parametrize("max_opening", [None, 0.05])
def test_selection_equals_its_definition_with_the_previous_implementation(detector, max_opening):
    """Detector._select (block-wise NMS, the collision test only on the survivors it needs, one k-d
    tree) returns exactly: the fitting candidates, best first, after full greedy NMS, that the dense
    collision test finds free, the first top_k, with their widths."""
    from conftest import box_scene
    from reference_postprocess import reference_gripper_collides, reference_nms_indices, reference_required_opening
    from scipy.spatial.transform import Rotation

    from model.detector import WIDTH_MARGIN

    rng = np.random.default_rng(5)
    scene = box_scene(20_000, seed=5).astype(np.float64)
    net_points = scene[rng.choice(len(scene), 2048, replace=False)]
    n = 1500  # below MAX_SEARCH: the definition's full NMS runs over all of them
    centres = net_points[rng.choice(len(net_points), 60, replace=False)]
    position = np.repeat(centres, n // 60, 0) + rng.normal(0, 0.01, (n, 3))
    cand = Grasps(position, Rotation.random(n, random_state=5).as_matrix(), DEFAULT_GRIPPER.max_opening, rng.random(n))
    to_input = (rotation_to_z([0.2, 0.1, 1.0]).T, np.array([0.3, -0.2, 0.1]))
    cloud_in = scene @ to_input[0].T + to_input[1]  # the posted cloud, in the input frame
    top_k = 30
    got, *_ = detector._select(cand, net_points, to_input, cloud_in, None, top_k, max_opening, None, 0.02, 5.0)

    ranked = cand.sorted_by_score()
    width = reference_required_opening(net_points, ranked, DEFAULT_GRIPPER, WIDTH_MARGIN)
    fits = np.flatnonzero(width <= max_opening) if max_opening else np.arange(n)
    survivors = fits[reference_nms_indices(ranked.position[fits], ranked.rotation[fits], ranked.score[fits])]
    opening = max_opening or DEFAULT_GRIPPER.max_opening
    hits = reference_gripper_collides(cloud_in, ranked[survivors].transformed(*to_input), DEFAULT_GRIPPER, opening)
    assert 0 < hits.sum() < len(hits) - top_k, "the scene should make the collision test matter"
    chosen = survivors[~hits][:top_k]
    expected = ranked[chosen].transformed(*to_input)
    assert len(got) == top_k
    for key in ("position", "rotation", "score"):
        np.testing.assert_array_equal(getattr(got, key), getattr(expected, key))
    want_width = (
        width[chosen]
        if max_opening
        else reference_required_opening(net_points, ranked[chosen], DEFAULT_GRIPPER, WIDTH_MARGIN)
    )
    np.testing.assert_array_equal(got.width, want_width)


CUDA = torch.cuda.is_available()


def test_the_gpu_paths_dense_neighbour_search_gives_the_cpu_grasps(monkeypatch):
    """On a CUDA device the network finds neighbours by dense distances (model.network.knn): the
    same Detector path, run here on the CPU with the dense search forced, gives the same grasps."""
    from conftest import box_scene

    from model import network

    shipped = Detector.load(None, device="cpu")
    pts = box_scene(3000, seed=7)
    options = {"top_k": 10, "collision_check": True}
    tree = shipped.detect(pts, **options).grasps

    def dense(query, source, k, distances=False):
        index = network.knn_dense(query, source, min(k, source.shape[1]))
        return (index, None) if distances else index

    monkeypatch.setattr(network, "knn", dense)
    dense = shipped.detect(pts, **options).grasps
    assert_same_grasps(tree, dense, atol=1e-5)


@pytest.mark.skipif(CUDA, reason="a CUDA device is present: the refusal of a missing one cannot be shown")
def test_a_cuda_device_torch_cannot_see_is_refused_by_name():
    with pytest.raises(DeviceError, match="'cuda'.*no CUDA device"):
        Detector.load(None, device="cuda")


@pytest.mark.skipif(not CUDA, reason="no CUDA device (torch.cuda.is_available() is False): GPU path not run")
def test_detector_on_cuda_gives_the_cpu_grasps():
    from conftest import box_scene

    pts = box_scene(3000, seed=7)
    on_cpu, on_gpu = (Detector.load(None, device=d) for d in ("cpu", "cuda"))
    assert next(on_gpu.model.parameters()).is_cuda
    for options in ({"top_k": 10}, {"top_k": 20, "collision_check": True}):
        # float32 on another device: scores agree to rounding; near-ties may swap, so compare the best few.
        a, b = (d.detect(pts, **options).grasps for d in (on_cpu, on_gpu))
        np.testing.assert_allclose(a.score[:5], b.score[:5], atol=1e-4)
        np.testing.assert_allclose(a.position[:5], b.position[:5], atol=1e-3)


def test_a_hand_dipping_into_the_table_is_raised_only_as_far_as_the_nearest_step_that_frees_it(detector):
    """A top-down grasp across the 4.5 mm plate whose fingertips dip 3 mm into the table beside it: the first
    step (5 mm) frees it, so its fingers close on the plate's sides. Raised 1 cm, the first step before protocol
    8, the fingertips would stop 7 mm up, above the plate's top (on the held-out set, above a domino's)."""
    from model.detector import BACKOFF_STEPS

    scene = plate_scene().astype(np.float64)
    approach, closing = np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])
    rotation = np.stack([approach, closing, np.cross(approach, closing)], axis=1)
    tip_depth = 0.003
    centre = np.array([0.0, 0.0, DEFAULT_GRIPPER.finger_depth / 2 - tip_depth])
    cand = Grasps(centre[None], rotation[None], DEFAULT_GRIPPER.max_opening, 1.0)
    identity = (np.eye(3), np.zeros(3))
    assert gripper_collides(scene, cand).all(), "where it stands, the fingertips are in the table"
    kept, _, back, _ = detector._backed_off(cand, scene, identity, scene, None, 1, None, None, 0.02, 5.0, margin=0.0)
    assert len(kept) == 1 and back == BACKOFF_STEPS[0]
    tips = kept.position[0, 2] - DEFAULT_GRIPPER.finger_depth / 2  # the hand points straight down
    assert 0 < tips < PLATE_THICKNESS, "the fingertips reach below the plate's top, clear of the table"
