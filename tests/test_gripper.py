import numpy as np

from model.geometry import Grasps, euler_to_matrix
from model.gripper import DEFAULT_GRIPPER as G, closing_region_mask, gripper_collides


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
