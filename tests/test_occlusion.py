"""model.occlusion: the range map of one viewpoint, and grasps whose fingers sweep the space just behind what it saw."""

import numpy as np
import pytest

from model.geometry import Grasps
from model.gripper import DEFAULT_GRIPPER, PRE_GRASP_BACKOFF
from model.occlusion import MAX_OFF_AXIS_DEG, OCCLUSION_CELL, OcclusionMap, finger_sweep

CAMERA = np.array([0.5, 0.0, 0.0])


def face() -> np.ndarray:
    """A 10 × 10 cm square at x = 0, 1 mm apart, seen face-on from CAMERA."""
    y, z = np.meshgrid(np.linspace(-0.05, 0.05, 101), np.linspace(-0.05, 0.05, 101))
    return np.column_stack([np.zeros(y.size), y.ravel(), z.ravel()])


def top_down(x: float) -> Grasps:
    """A grasp from above at (x, 0, 0) closing along x: one finger towards the camera, one behind the face."""
    approach, closing = np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])
    rotation = np.column_stack([approach, closing, np.cross(approach, closing)])
    return Grasps(np.array([[x, 0.0, 0.0]]), rotation[None], np.array([0.05]), np.array([1.0]))


def test_depth_behind_is_the_range_past_the_first_surface_on_the_line_of_sight():
    occ = OcclusionMap(face(), CAMERA)
    got = occ.depth_behind(np.array([[-0.02, 0.0, 0.0], [0.1, 0.01, 0.0], [0.0, 0.3, 0.0]]))
    assert got[0] == pytest.approx(0.02, abs=1e-3)  # 2 cm behind the face, straight along the ray
    assert got[1] == pytest.approx(-0.1, abs=2e-3)  # in front of it: seen to be free
    assert np.isnan(got[2])  # a direction in which no point was seen: nothing is claimed
    assert np.isnan(occ.depth_behind(np.array([[1.0, 0.0, 0.0]]))[0])  # behind the camera


def test_a_finger_passing_just_behind_a_seen_surface_marks_the_grasp_and_one_farther_behind_does_not():
    occ = OcclusionMap(face(), CAMERA)
    inner = DEFAULT_GRIPPER.max_opening / 2
    # Far finger's inner face 1 cm behind the face: inside the 0.5-3 cm band.
    assert occ.swept_unseen(top_down(inner - 0.01), depth=0.03).all()
    # Centred on the face: the far finger is 4.9 cm behind it, past a 3 cm band; the near one in seen free space.
    assert not occ.swept_unseen(top_down(0.0), depth=0.03).any()
    # ... unless the caller asks for a deeper band.
    assert occ.swept_unseen(top_down(0.0), depth=0.08).all()
    # Wholly in front of the face: nothing behind anything.
    assert not occ.swept_unseen(top_down(inner + 0.03), depth=0.08).any()


def test_the_sweep_covers_both_fingers_from_the_tip_back_over_the_approach():
    samples = finger_sweep(DEFAULT_GRIPPER)
    d = DEFAULT_GRIPPER.finger_depth
    assert samples[:, 0].max() == pytest.approx(d / 2)
    assert samples[:, 0].min() == pytest.approx(-d / 2 - PRE_GRASP_BACKOFF, abs=0.01)
    inner = DEFAULT_GRIPPER.max_opening / 2
    assert set(np.round(np.abs(samples[:, 1]), 6)) == {
        round(inner, 6),
        round(inner + DEFAULT_GRIPPER.finger_thickness, 6),
    }
    assert (samples[:, 1] > 0).sum() == (samples[:, 1] < 0).sum()


def test_a_wide_cloud_maps_a_bounded_grid_and_claims_nothing_beyond_it():
    def sight(polar_deg, azimuth_deg=0.0):
        """Unit directions from the camera, `polar_deg` off +z."""
        polar, azimuth = np.broadcast_arrays(np.radians(polar_deg), np.radians(azimuth_deg))
        return np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], -1)

    around = np.arange(0.0, 360.0, 1.0)
    # Rings 69° and 85° off +z (so the map's axis is +z), and one point each 0°, 60° and 80° off it, all 10 cm away.
    dirs = np.concatenate([sight(69.0, around), sight(85.0, around), sight(np.array([0.0, 60.0, 80.0]))])
    occ = OcclusionMap(CAMERA + 0.1 * dirs, CAMERA)
    side = 2 * np.tan(np.radians(MAX_OFF_AXIS_DEG)) / OCCLUSION_CELL + 2
    assert max(occ.nearest.shape) <= side  # not the tangent of 85°, 4x as many cells a side
    # Twice as far along those three directions: 10 cm behind what was seen at 0° and 60°; at 80°, no claim.
    behind = occ.depth_behind(CAMERA + 0.2 * sight(np.array([0.0, 60.0, 80.0])))
    assert behind[:2] == pytest.approx([0.1, 0.1], abs=1e-6)
    assert np.isnan(behind[2])
