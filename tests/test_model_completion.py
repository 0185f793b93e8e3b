"""Guessing the sides one camera did not see (model.completion)."""

import numpy as np
import pytest
from conftest import standing_cylinder_scene
from scipy.spatial import cKDTree

from model.completion import HiddenSides, mirror_guess, thin
from model.geometry import Grasps
from model.occlusion import SURFACE_THICKNESS, OcclusionMap

CAMERA = np.array([0.5, 0.1, 0.45])
UP = np.array([0.0, 0.0, 1.0])


@pytest.mark.parametrize("camera", [CAMERA, [0.4, 0.1, 0.45], [0.3, -0.3, 0.3], [-0.35, 0.2, 0.4]])
def test_a_cylinder_seen_from_one_side_gets_its_far_half_back(camera):
    # From either side, near or far, high or low.
    camera = np.asarray(camera)
    scene, seen, unseen = standing_cylinder_scene(camera)
    occlusion = OcclusionMap(scene, camera)
    guess = mirror_guess(thin(seen.astype(np.float64)), camera, UP, occlusion)
    # Where the far half is: the guess lies within a few millimetres of it, a little inside rather than beyond
    # (the nearest plane that shows almost as much), and covers it (its lowest centimetre is hidden by the
    # table's own edge of view, so the cover is judged above it).
    to_surface = cKDTree(unseen).query(guess)[0]
    assert len(guess) > 200 and np.median(to_surface) < 0.006 and np.percentile(to_surface, 95) < 0.008
    assert np.percentile(np.linalg.norm(guess[:, :2], axis=1), 95) < 0.04  # the radius is 4 cm
    cover = cKDTree(guess).query(unseen[unseen[:, 2] > 0.01])[0]
    assert np.median(cover) < 0.007
    # Only space the camera could not see is claimed, and nothing under the table the cylinder stands on.
    assert (occlusion.depth_behind(guess) > SURFACE_THICKNESS).all()
    assert guess[:, 2].min() > -SURFACE_THICKNESS


def test_nothing_is_guessed_from_straight_above_or_of_a_speck():
    above = np.array([0.0, 0.0, 0.6])
    scene, seen, _ = standing_cylinder_scene(above)
    assert len(mirror_guess(seen.astype(np.float64), above, UP, OcclusionMap(scene, above))) == 0
    speck = seen[np.linalg.norm(seen - seen[0], axis=1) < 0.002].astype(np.float64)
    assert len(mirror_guess(speck, CAMERA, UP, OcclusionMap(scene, CAMERA))) == 0


def test_a_grasp_whose_far_finger_ends_in_the_unseen_half_is_caught_and_one_around_it_is_not():
    # From the side, closing along the line of sight, the palm 5 mm off the cylinder (radius 4 cm): centred
    # on the axis the far finger passes beyond the back; centred on the seen half's centroid, 2r/pi (25 mm)
    # nearer the camera, it ends inside the back, where nothing was posted.
    scene, seen, _ = standing_cylinder_scene(CAMERA)
    view = -CAMERA * [1, 1, 0] / np.linalg.norm(CAMERA[:2])  # horizontal, camera to axis
    approach = np.array([-view[1], view[0], 0.0])
    rotation = np.column_stack([approach, view, np.cross(approach, view)])
    centred = np.array([0.0, 0.0, 0.05]) - 0.025 * approach
    grasps = Grasps(np.stack([centred, centred - 0.025 * view]), np.stack([rotation] * 2), np.zeros(2), np.zeros(2))
    sides = HiddenSides(seen, CAMERA, OcclusionMap(scene, CAMERA))
    assert sides.collides(grasps).tolist() == [False, True]
    # Each grasp's guess comes from its own closing region: the points it would close on.
    assert all(len(g) > 50 for g in sides.guesses(grasps))
