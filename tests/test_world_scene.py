"""The simulated world's scenes and cameras, in real PyBullet (issue 3)."""

import numpy as np
import pybullet as p
import pytest
from scipy.spatial import cKDTree

from evaluator.world import camera, objects, scene

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def models():
    specs = objects.random_urdfs_objects()
    return [objects.load_object(specs[i]) for i in (0, 1, 3, 4, 5, 6, 7)]


def test_split_is_4_to_1_by_identity_and_covers_the_set():
    train, val = objects.split_names("train"), objects.split_names("val")
    assert len(train) == 800 and len(val) == 200
    assert not set(train) & set(val)
    assert set(train) | set(val) == {s.name for s in objects.random_urdfs_objects()}


def test_concave_object_gets_its_convex_pieces(models):
    m = models[0]  # random_urdfs 000: five overlapping cubes, far from convex
    assert len(m.parts) == 5
    c = scene.empty_scene()
    body = objects.spawn(c.client, m)
    assert len(p.getCollisionShapeData(body, -1, physicsClientId=c.client)) == 5
    c.close()
    # Hidden faces (inside another cube) are not surface: no sample lies inside a piece.
    pts, _ = m.sample_surface(2000, seed=0)
    assert not m.inside(pts).any()


def test_single_object_scene_is_deterministic_and_at_rest(models):
    poses = []
    for seed in (3, 3, 4):
        sc = scene.make_single_object_scene(models[1], seed=seed)
        poses.append(sc.pose(sc.bodies[0]))
        lin, ang = p.getBaseVelocity(sc.bodies[0], physicsClientId=sc.client)
        assert max(map(abs, lin)) < 1e-2
        sc.close()
    np.testing.assert_allclose(poses[0], poses[1], atol=1e-9)
    assert np.abs(poses[0] - poses[2]).max() > 1e-3
    assert 0.0 < poses[0][2] < 0.1  # on the table, not through it


def test_clutter_scene_is_deterministic(models):
    def poses(seed):
        sc = scene.make_clutter_scene(models, seed=seed)
        out = np.stack([sc.pose(b) for b in sc.bodies])
        sc.close()
        return out

    a, b = poses(1), poses(1)
    assert a.shape == (7, 7)
    np.testing.assert_allclose(a, b, atol=1e-9)
    assert (a[:, 2] > -0.01).all()


def test_an_object_that_leaves_the_tray_while_the_pile_is_made_is_dropped_again(models, monkeypatch):
    # Seed 22: one of these objects bounces out of the tray (found by trying seeds 0-39; 5 of 40 need a re-drop).
    sc = scene.make_clutter_scene(models, seed=22)
    assert sc.redrops >= 1 and all(sc.in_workspace(b) for b in sc.bodies) and len(sc.bodies) == 7
    sc.close()
    monkeypatch.setattr(scene, "PLACEMENT_TRIES", 1)  # one drop each: the old pile, with the object outside
    sc = scene.make_clutter_scene(models, seed=22)
    assert sc.redrops == 0 and not all(sc.in_workspace(b) for b in sc.bodies)
    sc.close()


def test_table_depth_backprojects_onto_the_table_plane():
    sc = scene.empty_scene()
    T = camera.look_at([0.3, 0.1, 0.5], [0.0, 0.0, 0.0])
    pts = camera.depth_to_points(camera.render_depth(sc.client, T), T)
    sc.close()
    assert len(pts) > 100_000
    assert np.abs(pts[:, 2]).max() < 1e-3  # a wrong focal length or principal point tilts this


def test_fused_cloud_lies_on_the_object_surface(models):
    m = models[0]
    sc = scene.make_single_object_scene(m, seed=0)
    pose = sc.pose(sc.bodies[0])
    views = camera.views_around(pose[:3], 5, seed=0)
    clouds = camera.render_views(sc.client, views)
    sc.close()
    cloud = camera.fuse(clouds)
    assert len(cloud) > 5000 and (cloud[:, 2] > camera.TABLE_CLEARANCE).all()
    R, t = scene.object_pose_matrix(pose)
    surface, _ = m.sample_surface(200_000, seed=1)
    d, _ = cKDTree(surface @ R.T + t).query(cloud)
    assert np.percentile(d, 99) < 0.002 and d.max() < 0.004
    # Views see different sides: fused points cover more of the surface than one view.
    probe = surface[:3000] @ R.T + t
    probe = probe[probe[:, 2] > 0.003]  # the resting face is hidden by the table from every view

    def covered(c):
        return float(np.mean(cKDTree(c).query(probe)[0] < 0.003))

    assert covered(cloud) > covered(clouds[0]) + 0.1


def test_workspace_mask_is_the_box_above_the_table_and_the_evaluators_view_uses_it(models):
    lo, hi = camera.WORKSPACE
    pts = np.array([[0, 0, camera.TABLE_CLEARANCE], [0, 0, 0.01], [hi[0], lo[1], hi[2]], [hi[0] + 1e-3, 0, 0.01]])
    assert camera.in_workspace_mask(pts).tolist() == [False, True, True, False]
    assert np.array_equal(camera.crop(pts), pts[[1, 2]])
    # The evaluator's object points of a view are the dataset's crop of the same rendering.
    from evaluator.grasping import render_scene_cloud

    sc = scene.make_single_object_scene(models[1], seed=0)
    T = camera.views_around(sc.pose(sc.bodies[0])[:3], 1, seed=0)[0]
    objects_, body_ids, _ = render_scene_cloud(sc.client, T, seed=0)
    full = camera.depth_to_points(camera.render_depth(sc.client, T), T)
    sc.close()
    assert len(objects_) > 500 and (body_ids == sc.bodies[0]).all()
    assert np.array_equal(objects_, camera.crop(full).astype(np.float32))


def test_noise_and_subsampling_are_seeded():
    pts = np.random.default_rng(0).normal(size=(5000, 3))
    a, b = camera.subsample(pts, 1024, seed=2), camera.subsample(pts, 1024, seed=2)
    assert len(a) == 1024 and np.array_equal(a, b)
    assert not np.array_equal(a, camera.subsample(pts, 1024, seed=3))
    depth = np.full((4, 4), 0.5)
    n1, n2 = camera.add_depth_noise(depth, 7), camera.add_depth_noise(depth, 7)
    assert np.array_equal(n1, n2) and not np.array_equal(n1, depth)


def test_folder_of_bare_meshes_needs_an_explicit_scale(tmp_path):
    import trimesh

    trimesh.creation.box([40, 40, 40]).export(tmp_path / "cube.stl")
    with pytest.raises(ValueError, match="scale"):
        objects.folder_objects(tmp_path)
    (spec,) = objects.folder_objects(tmp_path, scale=0.001)
    assert np.allclose(objects.load_object(spec).mesh.extents, 0.04)
    with pytest.raises(objects.BrokenMeshError, match="implausible"):
        objects.load_object(objects.ObjectSpec("cube", spec.mesh_path, 1.0))  # 40 m: wrong units


def test_concave_mesh_is_decomposed_so_its_hole_stays_open(tmp_path, monkeypatch):
    import trimesh

    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path / "cache"))
    trimesh.creation.annulus(r_min=0.02, r_max=0.035, height=0.03).export(tmp_path / "ring.obj")
    (spec,) = objects.folder_objects(tmp_path, scale=1.0)
    ring = objects.load_object(spec)
    assert len(ring.parts) > 1  # one convex hull would fill the hole
    sc = scene.empty_scene()
    body = objects.spawn(sc.client, ring, [0, 0, 0.015])
    p.changeDynamics(body, -1, mass=0, physicsClientId=sc.client)  # hold the ring still
    ball = p.createMultiBody(
        0.01,
        p.createCollisionShape(p.GEOM_SPHERE, radius=0.01, physicsClientId=sc.client),
        -1,
        [0, 0, 0.06],
        physicsClientId=sc.client,
    )
    from evaluator.world import physics

    physics.step(sc.client, 240)
    z = p.getBasePositionAndOrientation(ball, physicsClientId=sc.client)[0][2]
    sc.close()
    assert z < 0.012, "the ball fell through the hole onto the table"


def test_a_mesh_whose_faces_all_lie_inside_its_pieces_has_no_surface_to_sample():
    import trimesh

    # Pieces 10 mm larger than the mesh on every side swallow it: nothing to sample.
    inner = trimesh.creation.box([0.02, 0.02, 0.02])
    outer = trimesh.creation.box([0.04, 0.04, 0.04]).vertices
    spec = objects.ObjectSpec("swallowed", "swallowed.obj", 1.0)
    model = objects.ObjectModel(spec, inner, [outer], "unused.obj", "unused.obj")
    with pytest.raises(objects.BrokenMeshError, match="swallowed: no outer surface"):
        model.sample_surface(100, seed=0)


def test_a_decomposition_slightly_larger_than_its_mesh_leaves_the_mesh_as_the_surface():
    import trimesh

    # The held-out toy cylinder's single piece is 0.2-0.6 mm larger than its mesh all round.
    inner = trimesh.creation.box([0.04, 0.04, 0.04])
    outer = trimesh.creation.box([0.041, 0.041, 0.041]).vertices
    model = objects.ObjectModel(objects.ObjectSpec("snug", "snug.obj", 1.0), inner, [outer], "unused.obj", "unused.obj")
    pts, nrm = model.sample_surface(200, seed=0)
    assert len(pts) == 200 and np.allclose(np.abs(pts).max(1), 0.02)  # on the mesh's faces
    np.testing.assert_array_equal(pts, model.sample_surface(200, seed=0)[0])  # seeded


def test_a_broken_urdf_in_a_folder_fails_only_its_own_object(tmp_path):
    import trimesh

    trimesh.creation.box([0.04, 0.04, 0.04]).export(tmp_path / "cube.obj")
    (tmp_path / "cube.urdf").write_text(
        '<robot name="cube"><link name="l"><collision><geometry>'
        '<mesh filename="cube.obj"/></geometry></collision></link></robot>'
    )
    (tmp_path / "broken.urdf").write_text("<robot><link")  # truncated XML
    specs = {s.name: s for s in objects.folder_objects(tmp_path)}
    assert set(specs) == {"cube", "broken"}
    assert np.allclose(objects.load_object(specs["cube"]).mesh.extents, 0.04)
    with pytest.raises(objects.BrokenMeshError, match="broken.urdf: unreadable URDF"):
        objects.load_object(specs["broken"])


def _household_model(family: str, index: int = 0):
    from evaluator.world import shapes

    i = shapes.FAMILIES.index(family) + index * len(shapes.FAMILIES)
    return objects.load_object(shapes.household_objects(i + 1, seed=0)[i])


@pytest.mark.parametrize("family", ["sphere", "roller"])
def test_rolling_objects_come_to_rest_in_the_workspace(family, monkeypatch):
    from evaluator.world import physics

    model = _household_model(family)
    for seed in range(3):
        sc = scene.make_single_object_scene(model, seed=seed)
        body = sc.bodies[0]
        assert physics.settle(sc.client, [body], max_steps=72)  # already at rest: three calm checks at once
        assert np.linalg.norm(sc.pose(body)[:2]) < 0.1 and sc.pose(body)[2] > 0
        sc.close()
    if family == "roller":  # with the old rolling friction a lying cylinder rolled off the table
        monkeypatch.setattr(physics, "ROLLING_FRICTION", 0.0001)
        sc = scene.make_single_object_scene(model, seed=0, tries=1)  # one drop: no gentle re-drop
        assert np.linalg.norm(sc.pose(sc.bodies[0])[:2]) > 0.5
        sc.close()


def test_tray_walls_are_collision_bodies_and_hold_a_dropped_pile():

    pile = [(0, "sphere"), (0, "roller"), (0, "can"), (1, "sphere"), (1, "roller"), (0, "capsule"), (0, "ring")]
    models = [_household_model(f, k) for k, f in pile]
    sc = scene.make_clutter_scene(models, seed=2)
    try:
        shapes_ = p.getCollisionShapeData(sc.tray, -1, physicsClientId=sc.client)
        assert len(shapes_) == 4 and all(s[2] == p.GEOM_BOX for s in shapes_)
        assert all(sc.in_tray(b) and sc.in_workspace(b) for b in sc.bodies)
        # A ball thrown at a wall at 1 m/s bounces back off it, it does not pass through.
        ball_shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.01, physicsClientId=sc.client)
        ball = p.createMultiBody(0.05, ball_shape, -1, [0.12, 0.12, 0.01], physicsClientId=sc.client)
        p.resetBaseVelocity(ball, [1.0, 0, 0], physicsClientId=sc.client)
        from evaluator.world import physics

        physics.step(sc.client, 240)
        x = p.getBasePositionAndOrientation(ball, physicsClientId=sc.client)[0][0]
        assert x < scene.TRAY_INNER_HALF
    finally:
        sc.close()


def test_every_clutter_camera_sees_the_whole_tray():
    """The views the clutter task takes (scene.tray_views) hold the tray's eight corners (rim and
    foot) inside the image, in front of the camera."""
    intr = camera.DEFAULT_INTRINSICS
    c = scene.TRAY_INNER_HALF + scene.TRAY_WALL_THICKNESS
    rim = np.array([[x, y, z] for x in (-c, c) for y in (-c, c) for z in (0.0, scene.TRAY_WALL_HEIGHT)])
    for T in scene.tray_views(100, seed=0):
        cam = (rim - T[:3, 3]) @ T[:3, :3]  # world -> camera frame (OpenCV: z forward)
        u = intr.fx * cam[:, 0] / cam[:, 2] + intr.cx
        v = intr.fy * cam[:, 1] / cam[:, 2] + intr.cy
        assert (cam[:, 2] > intr.near).all()
        assert ((u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)).all(), np.stack([u, v], 1)
