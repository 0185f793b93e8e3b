"""The Detector (docs/contracts.md): frames, determinism, batching, bad input, checkpoints."""

import numpy as np
import pytest
import torch

from model.checkpoint import load_checkpoint, save_checkpoint
from model.detector import Detection, Detector, rotation_to_z
from model.geometry import rotation_distance
from model.gripper import DEFAULT_GRIPPER
from model.network import GDN, knn, knn_dense, knn_kdtree, named_config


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
        assert set(d.timings) == {"preprocess_s", "network_s", "decode_nms_s"}


def test_max_opening_filters_wide_grasps(detector):
    d = detector.detect(cloud(seed=5), top_k=10, max_opening=0.03)
    assert np.all(d.grasps.width <= 0.03)


@pytest.mark.parametrize(
    "points, match",
    [
        (np.zeros((100, 2)), "shape"),
        (np.full((100, 3), np.nan), "non-finite"),
        (np.zeros((3, 3)), "at least"),
    ],
)
def test_bad_input_raises_clear_errors(detector, points, match):
    with pytest.raises(ValueError, match=match):
        detector.detect(points)


def test_bad_parameters_raise(detector):
    with pytest.raises(ValueError, match="up"):
        detector.detect(cloud(), up=(0, 0, 0))
    with pytest.raises(ValueError, match="top_k"):
        detector.detect(cloud(), top_k=0)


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
    with pytest.raises(ValueError, match="model.safetensors"):
        Detector.load(tmp_path)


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
