"""model.contact_normals: where each finger lands on the posted points, and whether the surface there lies
within the fingers' friction cone of the closing axis."""

import numpy as np
from conftest import CARD_HALF, THIN_ROD_RADIUS, box_scene, card_scene, lying_cylinder_scene, seen_faces, thin_rod_scene

from model.contact_normals import MIN_PAD_COS, FaceOutlines, PadCheck, SurfaceNormals, pad_alignment
from model.geometry import Grasps

RADIUS = 0.03  # lying_cylinder_scene's


def grasp(position, approach, closing) -> Grasps:
    approach, closing = np.asarray(approach, float), np.asarray(closing, float)
    approach, closing = approach / np.linalg.norm(approach), closing / np.linalg.norm(closing)
    rotation = np.column_stack([approach, closing, np.cross(approach, closing)])
    return Grasps(np.asarray(position, float)[None], rotation[None], np.array([0.08]), np.array([1.0]))


def test_fingers_square_on_a_cylinder_pass_and_fingers_on_its_seen_slopes_do_not():
    scene = lying_cylinder_scene()
    across = dict(approach=[0, 0, -1], closing=[0, 1, 0])  # from above, across the axis
    centred = grasp([0, 0, RADIUS], **across)
    assert not PadCheck(scene).misaligned(centred)[0]
    # 35 mm higher the fingertips reach only the upper flanks, 30 degrees off square (sin 30 = 15 mm / 30 mm),
    # beyond the friction cone (26.6 degrees): the squeeze would push the cylinder down out of the hand.
    raised = grasp([0, 0, RADIUS + 0.035], **across)
    np.testing.assert_allclose(pad_alignment(scene, raised)[0], np.cos(np.radians(30)), atol=0.05)
    assert PadCheck(scene).misaligned(raised)[0]
    # The same grasp passes a check whose cone is wider than 30 degrees.
    assert not PadCheck(scene, min_cos=np.cos(np.radians(35))).misaligned(raised)[0]


def test_a_face_the_view_did_not_see_is_not_judged():
    # The box as a camera up and to the side sees it: its -x face is not posted. A grasp from the +y side,
    # tilted down and turned a little, closing along -x: on that side the pad's edge crosses the top face
    # (parallel to the closing axis), and the finger would slide along it to the unseen face.
    seen = seen_faces(box_scene())
    approach = np.array([-0.18, 0.97, -0.18])
    closing = np.array([-0.98, -0.18, 0.0])
    closing -= closing @ approach / (approach @ approach) * approach
    g = grasp([0.014, -0.018, 0.091], approach=approach, closing=closing)
    alignment = pad_alignment(seen, g)[0]
    assert np.isnan(alignment[0]), "the unseen side is not judged"
    assert not PadCheck(seen).misaligned(g)[0]
    # What keeps it unjudged is the sliding rule: without it, the top face would count as the contact.
    assert pad_alignment(seen, g, sliding=0.0)[0][0] < 0.2
    # And on the box with every face posted, the same finger lands square on the -x face.
    assert not PadCheck(box_scene()).misaligned(g)[0]


def test_a_table_beside_a_thin_rod_tilts_its_normals_and_only_the_rods_points_judge_it_right():
    # From the side, along the rod, the fingers across it: the pads (4 to 24 mm above the table) cover its
    # widest line, 5 mm up, where the surface is square to them; such a grasp holds in the simulator.
    scene, rod = thin_rod_scene()
    g = grasp([0, 0, THIN_ROD_RADIUS + 0.009], approach=[1, 0, 0], closing=[0, 1, 0])
    # On the whole cloud, the table points within a normal's 8 mm tilt the edge's normals past the cone,
    # and the table beyond the edge makes both sides judged: the test would refuse it.
    assert (pad_alignment(scene, g)[0] < MIN_PAD_COS).all()
    assert PadCheck(scene).misaligned(g)[0]
    # On the rod's own points nothing seen lies beyond its widest line: nothing is known against it.
    assert np.isnan(pad_alignment(rod, g)).all()
    assert not PadCheck(rod).misaligned(g)[0]


def test_nothing_posted_near_a_grasp_judges_nothing():
    g = grasp([0, 0, RADIUS], approach=[0, 0, -1], closing=[0, 1, 0])
    assert np.isnan(pad_alignment(np.zeros((0, 3)), g)).all()
    assert not PadCheck(np.zeros((0, 3))).misaligned(g)[0]
    far = lying_cylinder_scene() + [1.0, 0, 0]
    assert np.isnan(pad_alignment(far, g)).all()


def test_a_card_seen_from_above_is_judged_by_its_outline_square_across_it_and_askew_across_its_corner():
    # Only the card's top face is posted: each pad's first contact slides on it, so the points alone judge
    # neither side. The outline does: across the card's width the pads meet its long sides square; along its
    # diagonal they meet its corners, whose edges nearer square lean 34 degrees off (cos 0.83), beyond the cone.
    _, card = card_scene()
    hx, hy, hz = CARD_HALF
    centre, down = [0, 0, hz], [0, 0, -1]
    across = grasp(centre, approach=down, closing=[0, 1, 0])
    diagonal = grasp(centre, approach=down, closing=[hx, hy, 0])
    turned = grasp(centre, approach=down, closing=[np.sin(np.radians(10)), np.cos(np.radians(10)), 0])
    for g in (across, diagonal, turned):
        assert np.isnan(pad_alignment(card, g)).all()
        assert not PadCheck(card).misaligned(g)[0]
    check = PadCheck(card, outlines=True)
    np.testing.assert_allclose(pad_alignment(card, across, outlines=check.outlines)[0], 1.0, atol=0.01)
    np.testing.assert_allclose(
        pad_alignment(card, diagonal, outlines=check.outlines)[0], hx / np.hypot(hx, hy), atol=0.03
    )
    # 10 degrees off square, the pads meet the long sides at cos 10 degrees: within the cone.
    np.testing.assert_allclose(
        pad_alignment(card, turned, outlines=check.outlines)[0], np.cos(np.radians(10)), atol=0.01
    )
    assert check.misaligned(diagonal)[0]
    assert not check.misaligned(across)[0] and not check.misaligned(turned)[0]


def test_a_disc_closed_off_its_centre_line_is_refused_once_the_pads_strip_misses_its_widest_line():
    # A 20 mm tall pad from above covers a strip 10 mm either side of the closing line. While the disc's
    # widest line along the closing axis lies in that strip, the pads meet it square; beyond, they meet it at
    # the strip's border, leaning by asin((offset - 10 mm) / 30 mm) (the sampled outline lies a little inside).
    _, disc = card_scene(disc=True)
    check = PadCheck(disc, outlines=True)
    radius, hz = CARD_HALF[0], CARD_HALF[2]
    refused = []
    for offset, lean_sin in ((0.008, 0.0), (0.015, 0.005 / radius), (0.025, 0.015 / radius)):
        g = grasp([offset, 0, hz], approach=[0, 0, -1], closing=[0, 1, 0])
        np.testing.assert_allclose(
            pad_alignment(disc, g, outlines=check.outlines)[0], np.sqrt(1 - lean_sin**2), atol=0.03
        )
        refused.append(bool(check.misaligned(g)[0]))
    assert refused == [False, False, True]  # leaning 0, 10 and 30 degrees: only the last beyond the cone


def test_a_neighbours_face_beside_a_gap_is_not_part_of_the_face():
    # Two cards at the same height, 10 mm apart: each is its own face, found once for all its points.
    _, card = card_scene()
    hx = CARD_HALF[0]
    both = np.concatenate([card, card + [2 * hx + 0.01, 0, 0]]).astype(np.float64)
    outlines = FaceOutlines(SurfaceNormals(both))
    seed = int(np.argmax(card[:, 1]))  # on the first card's long side
    _, corners = outlines.face(seed)
    assert corners[:, 0].max() <= hx + 1e-9  # nothing of the other card
    beside = int(np.argsort(np.linalg.norm(card - card[seed], axis=1))[5])  # another point of it: the same face
    assert outlines.face(beside)[1] is corners
    far = len(card) + seed
    assert outlines.face(far)[1][:, 0].min() >= hx + 0.01 - 1e-9
