"""The simulated gripper and the gripper geometry, against real PyBullet contacts (issue 3)."""

import numpy as np
import pybullet as p
import pytest
import trimesh

from evaluator.world import physics, scene
from evaluator.world.sim_gripper import SimGripper
from model.geometry import Grasps, rotation_from_approach_closing
from model.gripper import DEFAULT_GRIPPER as G
from model.gripper import closing_region_mask, gripper_collides

W, D, T, H, P = G.max_opening, G.finger_depth, G.finger_thickness, G.finger_height, G.palm_depth
TOP_DOWN = rotation_from_approach_closing([0, 0, -1.0], [0, 1.0, 0])


def make_box(client, half, centre, mass=0.0):
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=client)
    body = p.createMultiBody(mass, col, -1, list(centre), physicsClientId=client)
    p.changeDynamics(body, -1, lateralFriction=1.0, physicsClientId=client)
    return body


# Boxes (centre, half extents) in the grasp frame of a hand at the origin, and what they must give.
CASES = {
    "inside the closing region": ((0, 0, 0), (0.015, 0.015, 0.015), False, True),
    "through the left finger": ((0, W / 2 + T / 2, 0), (0.003, 0.003, 0.003), True, False),
    "through the palm": ((-D / 2 - P / 2, 0, 0), (0.005, 0.005, 0.005), True, False),
    "beyond the fingertips": ((D / 2 + 0.01, 0, 0), (0.005, 0.005, 0.005), False, False),
    "beside the fingers in z": ((0, 0, H / 2 + 0.008), (0.005, 0.005, 0.005), False, False),
    "wider than the opening": ((0, 0, 0), (0.005, W / 2 + 0.01, 0.005), True, True),
}


@pytest.mark.parametrize("case", list(CASES))
def test_collision_and_closing_region_agree_with_pybullet(case):
    centre, half, collides, encloses = CASES[case]
    client = physics.connect()
    try:
        hand = SimGripper(client)
        # A rotated, shifted hand, so frames and not just axes are compared.
        R = rotation_from_approach_closing([0.3, -0.2, -1.0], [1.0, 0.4, 0.0])
        t = np.array([0.1, -0.05, 0.5])
        hand._teleport(t, Grasps(t, R, W, 0).quaternion()[0])
        q = Grasps(t, R, W, 0).quaternion()[0]
        world_centre = R @ np.array(centre) + t
        box = make_box(client, half, world_centre)
        p.resetBasePositionAndOrientation(box, world_centre, q, physicsClientId=client)
        p.performCollisionDetection(physicsClientId=client)
        touching = any(c[8] < 0 for c in p.getClosestPoints(hand.body, box, 0.0, physicsClientId=client))
        surface = trimesh.creation.box(2 * np.array(half)).sample(6000, seed=0) @ R.T + world_centre
        grasp = Grasps(t, R, W, 0)
        assert touching == collides, "PyBullet contact"
        assert bool(gripper_collides(surface, grasp)[0]) == collides, "model.gripper.gripper_collides"
        assert bool(closing_region_mask(surface, grasp)[0].any()) == encloses
    finally:
        physics.disconnect(client)


@pytest.fixture()
def table_scene():
    sc = scene.empty_scene()
    yield sc
    sc.close()


def test_gripper_lifts_a_box_between_its_fingers(table_scene):
    client = table_scene.client
    box = make_box(client, (0.02, 0.02, 0.02), (0, 0, 0.02), mass=0.1)
    physics.settle(client, [box])
    out = SimGripper(client).execute([0, 0, 0.03], TOP_DOWN, box)
    assert out.success, out
    assert out.reason == "success" and out.lift_height > 0.1
    assert 0.035 < out.opening < 0.045  # closed on the 4 cm box


def test_empty_grasp_fails(table_scene):
    client = table_scene.client
    box = make_box(client, (0.02, 0.02, 0.02), (0.3, 0.3, 0.02), mass=0.1)
    out = SimGripper(client).execute([0, 0, 0.03], TOP_DOWN, box)
    assert not out.success and out.reason == "empty_grasp"
    assert out.opening < 0.005  # the fingers closed on nothing
    assert out.closed_on == ((), ())


def test_an_empty_grasp_names_what_each_finger_closed_on(table_scene):
    # Two 2 cm cubes 2 cm apart, the grasp between them: each finger closes on one, and only one of
    # them is the target.
    client = table_scene.client
    target = make_box(client, (0.01, 0.01, 0.01), (0, 0.02, 0.01), mass=0.05)
    neighbour = make_box(client, (0.01, 0.01, 0.01), (0, -0.02, 0.01), mass=0.05)
    physics.settle(client, [target, neighbour])
    out = SimGripper(client).execute([0, 0, 0.025], TOP_DOWN, target)
    assert out.reason == "empty_grasp", out
    assert sorted(out.closed_on) == sorted([(target,), (neighbour,)])


def test_contact_before_closing_fails(table_scene):
    client = table_scene.client
    box = make_box(client, (0.02, 0.02, 0.02), (0, 0, 0.02), mass=0.1)
    physics.settle(client, [box])
    # Shifted along the closing axis: the right finger comes down onto the box's top.
    out = SimGripper(client).execute([0, 0.045, 0.03], TOP_DOWN, box)
    assert not out.success and out.reason == "contact_before_closing"
    assert out.touched == (box,)  # what it hit is recorded, and where: on the box's top face (z = 4 cm)
    assert out.contact_points and all(abs(pt[2] - 0.04) < 0.002 for pt in out.contact_points)
    z = p.getBasePositionAndOrientation(box, physicsClientId=client)[0][2]
    assert abs(z - 0.02) < 0.005  # and the hand stopped there


def test_bad_rotation_is_refused(table_scene):
    hand = SimGripper(table_scene.client)
    with pytest.raises(ValueError, match="orthonormal"):
        hand.execute([0, 0, 0.1], np.ones((3, 3)), 0)


def test_gripper_holds_the_heaviest_household_object(table_scene):
    """A standing can as heavy and as wide as a household shape may be (shapes.MASS_RANGE,
    MAX_GRASP_WIDTH) is lifted and held by the pinned squeeze; the old 2.5 N let it drop."""
    from evaluator.world.shapes import MASS_RANGE, MAX_GRASP_WIDTH
    from evaluator.world.sim_gripper import ExecutionParams

    client, r, h = table_scene.client, MAX_GRASP_WIDTH / 2 - 0.001, 0.11
    col = p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=h, physicsClientId=client)
    can = p.createMultiBody(MASS_RANGE[1], col, -1, [0, 0, h / 2], physicsClientId=client)
    p.changeDynamics(can, -1, lateralFriction=physics.OBJECT_FRICTION, physicsClientId=client)
    physics.settle(client, [can])
    grasp_centre = [0, 0, h - 0.015]  # fingers over the top 3.5 cm, palm 5 mm above the lid
    hand = SimGripper(client, params=ExecutionParams(grip_force=2.5))
    weak = hand.execute(grasp_centre, TOP_DOWN, can)
    assert weak.reason == "dropped"  # 2 x 0.5 x 2.5 N holds 255 g, not 400 g
    physics.settle(client, [can])
    hand.params = ExecutionParams()  # the pinned physics.GRIP_FORCE
    out = hand.execute(grasp_centre, TOP_DOWN, can)
    assert out.success, out
    assert out.lift_height > 0.1 and abs(out.opening - 2 * r) < 0.004


@pytest.mark.parametrize("tray", [True, False])
def test_the_hand_must_clear_the_tray_walls(tray):
    """A 2 cm cube against a tray wall: a grasp whose outer finger comes down on the wall fails
    there (and lifts the cube where there is no tray); closing along the wall lifts it."""
    sc = scene.empty_scene(tray=tray)
    try:
        client, x = sc.client, scene.TRAY_INNER_HALF - 0.011
        box = make_box(client, (0.01, 0.01, 0.01), (x, 0, 0.01), mass=0.05)
        physics.settle(client, [box])
        hand = SimGripper(client)
        across = rotation_from_approach_closing([0, 0, -1.0], [1.0, 0, 0])  # the outer finger over the wall
        out = hand.execute([x - 0.039, 0, 0.022], across, box)
        assert out.success != tray and (out.success or out.reason == "contact_before_closing"), out
        if tray:  # named as the report names it
            from evaluator.grasping import touched_names

            assert touched_names(sc, out.touched, box) == ["tray"]
        p.resetBasePositionAndOrientation(box, [x, 0, 0.01], [0, 0, 0, 1], physicsClientId=client)  # where it was
        physics.settle(client, [box])
        out = hand.execute([x, 0, 0.022], TOP_DOWN, box)
        assert out.success, out
    finally:
        sc.close()


def test_clear_environment_gives_the_service_the_table_and_the_trays_walls_as_keep_out_boxes():
    import argparse

    from evaluator.grasping import CLEARANCE, PROTOCOL, detect_options, protocol_params, render_scene_cloud
    from model.detector import in_boxes

    def boxes(opts):
        v = opts["keep_out"]
        return [(v[k : k + 3], v[k + 3 : k + 6]) for k in range(0, len(v), 6)]

    sc = scene.empty_scene(seed=0, tray=True)
    try:
        # A box 1 cm from a wall and one taller than the walls 2 mm from another (its top beside the wall's, which
        # a box "outside the tray's inside" would catch): their points lie in no keep-out box, every wall and table
        # point in one.
        make_box(sc.client, (0.02, 0.02, 0.02), (scene.TRAY_INNER_HALF - 0.03, 0.0, 0.02))
        make_box(sc.client, (0.02, 0.02, 0.06), (-scene.TRAY_INNER_HALF + 0.022, 0.0, 0.06))
        camera_pose = scene.tray_views(1, seed=3)[0]
        objects, _, environment = render_scene_cloud(sc.client, camera_pose, seed=0, walls=(sc.tray,))
        assert len(objects) > 200 and len(environment) > 200
        opts = detect_options(sc, clear_environment=True)
        assert opts["collision_check"] and opts["collision_margin"] == CLEARANCE
        assert detect_options(sc, clear_environment=True, clearance=0.002)["collision_margin"] == 0.002
        assert len(boxes(opts)) == 5  # the table and 4 walls
        assert not in_boxes(objects, boxes(opts)).any() and in_boxes(environment, boxes(opts)).all()
        without = detect_options(sc, clear_environment=False)
        assert "keep_out" not in without
        assert (without["workspace_min"], without["workspace_max"]) == (opts["workspace_min"], opts["workspace_max"])
    finally:
        sc.close()
    # Without a tray the table alone.
    sc = scene.empty_scene(seed=0)
    try:
        assert len(boxes(detect_options(sc, clear_environment=True))) == 1
    finally:
        sc.close()
    # The run records them all, so a folder run another way is not resumed.
    assert protocol_params(argparse.Namespace(clear_environment=False, clearance=None, antipodal_check=True)) == {
        "protocol": PROTOCOL,
        "clear_environment": False,
        "clearance": CLEARANCE,
        "antipodal_check": True,
        "camera_position": True,
        "outline_check": True,
    }
    assert protocol_params(argparse.Namespace(clear_environment=True, clearance=0.01))["clearance"] == 0.01
    # --complete-hidden is recorded only when asked, so every folder made without it still resumes.
    hidden = argparse.Namespace(clear_environment=True, clearance=None, complete_hidden=True)
    assert protocol_params(hidden)["complete_hidden"] is True
    # The guess needs the camera: with --no-camera-position the flag is neither asked nor recorded.
    assert "complete_hidden" not in protocol_params(argparse.Namespace(**{**vars(hidden), "camera_position": False}))
    # Each filter flag is recorded on or off (--no-camera-position turns the outlines off too, and
    # --no-antipodal-check both), so a folder run with one is not resumed without it.
    no_outlines = argparse.Namespace(clear_environment=True, clearance=None, outline_check=False)
    assert protocol_params(no_outlines) == {
        "protocol": PROTOCOL,
        "clear_environment": True,
        "clearance": CLEARANCE,
        "antipodal_check": True,
        "camera_position": True,
        "outline_check": False,
    }
    no_camera = argparse.Namespace(clear_environment=True, clearance=None, antipodal_check=True, camera_position=False)
    assert protocol_params(no_camera) == {
        "protocol": PROTOCOL,
        "clear_environment": True,
        "clearance": CLEARANCE,
        "antipodal_check": True,
        "camera_position": False,
        "outline_check": False,
    }
    assert protocol_params(argparse.Namespace(**{**vars(no_camera), "antipodal_check": False})) == {
        "protocol": PROTOCOL,
        "clear_environment": True,
        "clearance": CLEARANCE,
        "antipodal_check": False,
        "camera_position": False,
        "outline_check": False,
    }
