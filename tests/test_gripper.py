import numpy as np
from conftest import box_scene
from reference_postprocess import reference_gripper_collides
from scipy.spatial.transform import Rotation

from model.geometry import Grasps, euler_to_matrix
from model.gripper import DEFAULT_GRIPPER as G
from model.gripper import (
    PRE_GRASP_BACKOFF,
    CloudIndex,
    body_reach,
    closing_region_mask,
    gripper_collides,
    hand_hull,
    held_counts,
    hull_enters_boxes,
)


def box_cloud(center, size, n=400, seed=0):
    r = np.random.default_rng(seed)
    return np.asarray(center) + (r.random((n, 3)) - 0.5) * np.asarray(size)


def grasp_at(pos, angles=(0.0, 0.0, 0.0)):
    return Grasps(np.asarray([pos], float), euler_to_matrix(np.asarray([angles], float)), G.max_opening, 1.0)


def test_box_between_fingers_is_in_closing_region_and_free():
    cloud = box_cloud([0, 0, 0], [0.02, 0.05, 0.01])
    g = grasp_at([0, 0, 0])
    assert closing_region_mask(cloud, g).all()
    assert not gripper_collides(cloud, g).any()


def test_box_through_a_finger_collides():
    y = G.max_opening / 2 + G.finger_thickness / 2
    cloud = box_cloud([0, y, 0], [0.01, 0.004, 0.01])
    g = grasp_at([0, 0, 0])
    assert gripper_collides(cloud, g).all()
    assert not closing_region_mask(cloud, g).any()


def test_box_in_the_palm_collides_and_rotation_is_respected():
    # Approach along -z (r_y = +90°): the palm sits above the grasp centre.
    g = grasp_at([0, 0, 0], (0.0, np.pi / 2, 0.0))
    np.testing.assert_allclose(g.approach[0], [0, 0, -1], atol=1e-12)
    palm_z = G.finger_depth / 2 + G.palm_depth / 2
    assert gripper_collides(box_cloud([0, 0, palm_z], [0.005] * 3), g).all()
    assert not gripper_collides(box_cloud([0, 0, -palm_z - 0.05], [0.005] * 3), g).any()


def test_empty_cloud_and_opening():
    g = grasp_at([0, 0, 0])
    assert not gripper_collides(np.zeros((0, 3)), g).any()
    assert closing_region_mask(np.zeros((0, 3)), g).shape == (1, 0)
    # A point 3 cm off-centre along y: inside at full opening, inside the finger at 5 cm opening.
    p = np.array([[0.0, 0.03, 0.0]])
    assert closing_region_mask(p, g)[0, 0] and not closing_region_mask(p, g, opening=0.05)[0, 0]
    assert gripper_collides(p, g, opening=0.05)[0]


# ---------------------------------------------------------------- against the previous implementation


def grasps_near(cloud, n, seed, spread=0.02):
    """Grasps at random orientations around random cloud points: about half touch the cloud."""
    rng = np.random.default_rng(seed)
    pos = cloud[rng.integers(0, len(cloud), n)] + rng.normal(0, spread, (n, 3))
    return Grasps(pos, Rotation.random(n, random_state=seed).as_matrix(), G.max_opening, 1.0)


def test_collides_equals_the_previous_implementation():
    for seed in range(3):
        cloud = box_scene(6000, seed=seed).astype(np.float64)
        g = grasps_near(cloud, 300, seed, spread=0.03)
        for opening, margin in ((None, 0.0), (0.05, 0.0), (None, 0.002), (0.03, 0.004)):
            ref = reference_gripper_collides(cloud, g, G, opening, margin)
            assert 0.05 < ref.mean() < 0.95  # both answers occur
            np.testing.assert_array_equal(gripper_collides(cloud, g, G, opening, margin), ref)


def test_cloud_index_with_a_region_answers_alike():
    cloud = box_scene(4000, seed=7).astype(np.float64)
    g = grasps_near(cloud, 200, 8)
    region = (g.position.min(0), g.position.max(0))
    index = CloudIndex(cloud, region, body_reach(G))
    assert len(index) <= len(cloud)
    np.testing.assert_array_equal(index.collides(g, G), reference_gripper_collides(cloud, g, G))
    # Boxes that touch points only at a face, within rounding: a point on the finger's inner face.
    face = Grasps(np.zeros((1, 3)), np.eye(3)[None], G.max_opening, 1.0)
    on_face = np.array([[0.0, G.max_opening / 2, 0.0], [0.0, -G.max_opening / 2 + 1e-12, 0.0]])
    np.testing.assert_array_equal(gripper_collides(on_face, face), reference_gripper_collides(on_face, face))


def test_hull_enters_boxes_is_the_overlap_of_the_two_solids():
    """The separating-axis answer against the hull sampled on a 2 mm grid: a sample inside the box means
    overlap, and an overlap puts some sample within half the grid's diagonal of the box."""
    rng = np.random.default_rng(3)
    n = 600
    g = Grasps(rng.uniform(-0.1, 0.1, (n, 3)), Rotation.random(n, random_state=4).as_matrix(), G.max_opening, 1.0)
    box = (np.array([-0.03, -0.02, -0.01]), np.array([0.04, 0.05, 0.0]))
    lower, upper = hand_hull(G, 0.05, sweep=PRE_GRASP_BACKOFF)
    entered = hull_enters_boxes(g, [box, (np.full(3, 5.0), np.full(3, 6.0))], lower, upper)
    assert 0.1 < entered.mean() < 0.9
    step = 0.002
    axes = [np.append(np.arange(lower[k], upper[k], step), upper[k]) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    tolerance = step * np.sqrt(3) / 2
    for m in range(n):
        world = grid @ g.rotation[m].T + g.position[m]
        inside = ((world >= box[0]) & (world <= box[1])).all(1).any()
        near = ((world >= box[0] - tolerance) & (world <= box[1] + tolerance)).all(1).any()
        assert entered[m] if inside else True, m
        assert near if entered[m] else True, m
    # From the fingertips back past the palm and the way in, across both fingers' outer faces, one finger high.
    d, t, h, p = G.finger_depth, G.finger_thickness, G.finger_height, G.palm_depth
    np.testing.assert_allclose(lower, [-d / 2 - p - PRE_GRASP_BACKOFF, -0.025 - t, -h / 2])
    np.testing.assert_allclose(upper, [d / 2, 0.025 + t, h / 2])
    assert not hull_enters_boxes(g, [], lower, upper).any()


def test_held_counts_are_the_closing_region_masks_sums():
    cloud = box_scene(3000, seed=14).astype(np.float64)
    g = grasps_near(cloud, 150, 15)
    counts = held_counts(cloud, g, G)
    np.testing.assert_array_equal(counts, closing_region_mask(cloud, g, G).sum(1))
    assert counts.min() == 0 < counts.max()
    assert held_counts(cloud, Grasps.empty()).shape == (0,)


def test_collides_edge_cases():
    cloud = box_scene(2000, seed=9).astype(np.float64)
    far = Grasps(np.full((5, 3), 3.0), np.tile(np.eye(3), (5, 1, 1)), G.max_opening, 1.0)  # no point in reach
    assert not gripper_collides(cloud, far).any()
    dense = np.random.default_rng(1).uniform(-0.2, 0.2, (20000, 3))  # points everywhere: every hand hits
    g = grasps_near(dense, 50, 2, spread=0.0)
    assert gripper_collides(dense, g).all()
    assert gripper_collides(cloud, Grasps.empty()).shape == (0,)


def test_non_finite_grasps_collide_with_nothing_as_before():
    cloud = box_scene(2000, seed=10).astype(np.float64)
    g = grasps_near(cloud, 40, 11)
    g.position[::5] = np.nan
    g.rotation[1::7] = np.inf
    with np.errstate(invalid="ignore"):  # the reference multiplies the non-finite values through
        ref = reference_gripper_collides(cloud, g)
    np.testing.assert_array_equal(gripper_collides(cloud, g), ref)
