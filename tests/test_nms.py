import numpy as np
from reference_postprocess import reference_nms_indices
from scipy.spatial.transform import Rotation

from model.geometry import ROLL_FLIP, Grasps, euler_to_matrix
from model.nms import grasp_nms, nms_indices


def make(positions, rotations, scores):
    return Grasps(np.asarray(positions, float), np.asarray(rotations, float), 0.05, scores)


def rot(deg_z):
    return euler_to_matrix(np.array([0.0, 0.0, np.deg2rad(deg_z)]))


def test_near_duplicate_is_removed_and_best_kept():
    g = make([[0, 0, 0], [0.005, 0, 0]], [rot(0), rot(2)], [0.5, 0.9])
    kept = grasp_nms(g)
    assert len(kept) == 1 and kept.score[0] == 0.9


def test_roll_flipped_twin_is_removed():
    R = Rotation.random(random_state=1).as_matrix()
    g = make([[0, 0, 0], [0, 0, 0.001]], [R, R @ ROLL_FLIP], [0.9, 0.8])
    assert len(grasp_nms(g)) == 1


def test_distinct_grasps_are_kept_in_score_order():
    # Far apart in translation, or close but rotated well beyond 5° in d (= 10° geodesic).
    g = make([[0, 0, 0], [0.05, 0, 0], [0, 0, 0.001]], [rot(0), rot(0), rot(30)], [0.2, 0.7, 0.5])
    kept = grasp_nms(g)
    assert list(kept.score) == [0.7, 0.5, 0.2]


def test_thresholds_are_parameters():
    # 8° geodesic apart = 4° in d: suppressed at 5°, kept at 3°.
    g = make([[0, 0, 0], [0, 0, 0]], [rot(0), rot(8)], [0.9, 0.8])
    assert len(grasp_nms(g, max_angle_deg=5.0)) == 1
    assert len(grasp_nms(g, max_angle_deg=3.0)) == 2
    g2 = make([[0, 0, 0], [0.03, 0, 0]], [rot(0), rot(0)], [0.9, 0.8])
    assert len(grasp_nms(g2)) == 2 and len(grasp_nms(g2, max_distance=0.05)) == 1


def test_max_keep_matches_full_nms_prefix():
    rng = np.random.default_rng(0)
    n = 2000
    g = make(rng.uniform(0, 0.1, (n, 3)), Rotation.random(n, random_state=2).as_matrix(), rng.random(n))
    full = grasp_nms(g)
    top = grasp_nms(g, max_keep=10)
    assert len(top) == 10
    np.testing.assert_array_equal(top.score, full.score[:10])
    # No two kept grasps are within both thresholds of each other.
    from model.geometry import within_pose_threshold

    close = within_pose_threshold(full.position, full.rotation, full.position, full.rotation, 0.02, np.deg2rad(5))
    np.fill_diagonal(close, False)
    assert not close.any()


def test_empty_input():
    assert len(grasp_nms(Grasps.empty())) == 0


# ---------------------------------------------------------------- against the previous implementation


def clustered_candidates(seed: int, points: int = 40, cells: int = 150) -> Grasps:
    """Laid out as the network's are: each grasp point carries many orientations, positions
    jittered around it, so most candidates sit within 2 cm of many others."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.05, 0.05, (points, 3))
    n = points * cells
    pos = np.repeat(centres, cells, 0) + rng.normal(0, 0.008, (n, 3))
    return make(pos, Rotation.random(n, random_state=seed).as_matrix(), rng.random(n).astype(np.float32))


def test_nms_indices_equal_the_previous_implementation():
    for seed in range(3):
        g = clustered_candidates(seed)
        for max_keep in (1, 10, 50, 100, 300):
            ref = reference_nms_indices(g.position, g.rotation, g.score, max_keep=max_keep)
            np.testing.assert_array_equal(nms_indices(g.position, g.rotation, g.score, max_keep=max_keep), ref)
        few = g[:1500]  # every survivor kept: the reference's full NMS is slow on many
        np.testing.assert_array_equal(
            nms_indices(few.position, few.rotation, few.score),
            reference_nms_indices(few.position, few.rotation, few.score),
        )


def test_tied_and_nan_scores_keep_the_stable_order():
    g = clustered_candidates(3, points=30, cells=200)  # 6000 candidates: more than the sorted head
    scores = np.round(g.score * 4) / 4  # five distinct values: thousands of ties at every cut
    scores[::7] = np.nan
    for max_keep in (5, 200, 2000):
        ref = reference_nms_indices(g.position, g.rotation, scores, max_keep=max_keep)
        np.testing.assert_array_equal(nms_indices(g.position, g.rotation, scores, max_keep=max_keep), ref)


def test_pair_squared_distances_round_as_the_difference_array():
    """NMS decides its doubtful pairs on these sums: they must equal the reference's, bit for bit."""
    from model.nms import _pair_squared_distances

    rng = np.random.default_rng(4)
    a, b = rng.normal(0, 0.02, (300, 3)), rng.normal(0, 0.02, (400, 3))
    diff = a[:, None, :] - b[None, :, :]
    ia, ib = np.meshgrid(np.arange(300), np.arange(400), indexing="ij")
    pairs = _pair_squared_distances(a[ia.ravel()], b[ib.ravel()]).reshape(300, 400)
    np.testing.assert_array_equal(pairs, np.einsum("abk,abk->ab", diff, diff))


def test_decisions_at_the_thresholds_are_the_reference_ones():
    """Pairs placed within an ulp of 2 cm and of 5°, near the origin and 900 m from it: the matrix
    products cannot decide them, the exact recomputation must."""
    from model.nms import _similar

    rng = np.random.default_rng(6)
    n = 400
    for origin in (0.0, 900.0):
        base = origin + rng.uniform(-0.05, 0.05, (n, 3))
        direction = rng.normal(size=(n, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        other = base + direction * 0.02 * (1 + rng.integers(-3, 4, n)[:, None] * 1e-16)
        angle = np.deg2rad(10.0) * (1 + rng.integers(-3, 4, n) * 1e-15)  # d = half the geodesic angle
        rots = Rotation.random(n, random_state=6).as_matrix()
        turned = rots @ Rotation.from_rotvec(np.column_stack([np.zeros(n), np.zeros(n), angle])).as_matrix()
        close = np.where(rng.random(n)[:, None] < 0.5, base, other)
        g = make(np.concatenate([base, close]), np.concatenate([rots, turned]), np.r_[np.ones(n), np.zeros(n)])
        pos, cols = g.position, g.rotation.transpose(0, 2, 1).reshape(-1, 9)
        from reference_postprocess import _similar as reference_similar

        from model.geometry import trace_threshold

        t = trace_threshold(np.deg2rad(5.0))
        np.testing.assert_array_equal(
            _similar(pos[:n], cols[:n], pos[n:], cols[n:], 0.02**2, t),
            reference_similar(pos[:n], cols[:n], pos[n:], cols[n:], 0.02**2, t),
        )
