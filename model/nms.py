"""Grasp non-maximum suppression as the paper uses it (numpy only).

Sort by score; keep the best remaining grasp and suppress every grasp within `max_distance`
in translation and within `max_angle_deg` in the paper's rotation distance d (symmetric in the
roll flip) of it; repeat. The result is exactly greedy NMS. To keep arrays small, candidates are
taken in score-ordered blocks: a block is first checked against every grasp kept so far (one
vectorised test: matrix products, with the pairs they leave in doubt recomputed, so every
decision is the reference's), then the greedy keep loop runs inside the block. The only Python loop is that
keep loop, and it stops as soon as `max_keep` grasps are kept, so top-k costs little; for the
same reason only the best few thousand scores are sorted first (a partial sort), the rest only
if the loop runs past them. GreedyNMS is that block loop on its own, for a caller that feeds
score-ordered candidates and stops when it has enough (Detector._select).
"""

from __future__ import annotations

import numpy as np

from .geometry import SAME_GRASP_ANGLE_DEG, SAME_GRASP_DISTANCE, Grasps, trace_threshold


def _pair_squared_distances(pos_a: np.ndarray, pos_b: np.ndarray) -> np.ndarray:
    """(P,) squared distances of paired positions as the reference rounds them: the difference
    summed as (x² + z²) + y², the order numpy's einsum("abk,abk->ab") sums it in."""
    d = pos_a - pos_b
    return (d[:, 0] * d[:, 0] + d[:, 2] * d[:, 2]) + d[:, 1] * d[:, 1]


def _pair_traces(cols_a: np.ndarray, cols_b: np.ndarray) -> np.ndarray:
    """(P,) symmetric traces of paired rotation columns as the reference rounds them: approach
    column, plus |closing + third| to cover the roll flip; each column-dot (a0 b0 + a1 b1) + a2 b2."""
    c = cols_a * cols_b
    return c[:, 0:3].sum(1) + np.abs(c[:, 3:6].sum(1) + c[:, 6:9].sum(1))


# Matrix products give every pair's squared distance and trace within a few ulps of the reference's
# values (other order, FMA, |a|² + |b|² - 2 a·b: ulps of the squared norms): a pair farther than
# this from a threshold is decided alike; the few closer ones are recomputed as the reference does.
DOUBT = 1e-12


def _similar(pos_a, cols_a, pos_b, cols_b, max_d2: float, min_trace: float) -> np.ndarray:
    """(A, B) bool: pairs within the translation and (symmetric) rotation thresholds, decided
    exactly as the reference (tests/reference_postprocess.py) decides them; three matrix products
    do the work, cheaper than an (A, B, 3) difference array and gathered pairs."""
    norm_a, norm_b = np.einsum("ak,ak->a", pos_a, pos_a), np.einsum("bk,bk->b", pos_b, pos_b)
    d2 = pos_a @ (-2.0 * pos_b.T)
    d2 += norm_a[:, None]
    d2 += norm_b[None, :]
    d2_doubt = DOUBT + 1e-13 * (norm_a.max(initial=0.0) + norm_b.max(initial=0.0))
    tr = np.abs(cols_a[:, 3:] @ cols_b[:, 3:].T)  # closing and third columns at once
    tr += cols_a[:, :3] @ cols_b[:, :3].T
    surely = (d2 < max_d2 - d2_doubt) & (tr > min_trace + DOUBT)
    maybe = (d2 < max_d2 + d2_doubt) & (tr > min_trace - DOUBT)
    ja, jb = np.nonzero(maybe & ~surely)
    if len(ja):
        surely[ja, jb] = (_pair_squared_distances(pos_a[ja], pos_b[jb]) < max_d2) & (
            _pair_traces(cols_a[ja], cols_b[jb]) > min_trace
        )
    return surely


def best_first(scores: np.ndarray, head: int):
    """(the first `head` or more indices of the descending stable score order, a function that
    returns the rest of that order, or None when nothing is left): sorting all of a cloud's
    candidates costs more than the NMS of a top-k needs. Ties at the cut all go into the head."""
    neg = -scores
    if head >= len(neg):
        return np.argsort(neg, kind="stable"), None
    cut = np.partition(neg, head - 1)[head - 1]
    if np.isnan(cut):  # NaN scores sort last; fewer real ones than the head: just sort all
        return np.argsort(neg, kind="stable"), None
    first = np.flatnonzero(neg <= cut)  # ascending indices, so a stable sort keeps ties by index

    def rest():
        later = np.flatnonzero(~(neg <= cut))  # NaN too
        return later[np.argsort(neg[later], kind="stable")]

    return first[np.argsort(neg[first], kind="stable")], rest


class GreedyNMS:
    """Greedy NMS fed in score order, a block at a time: `keep` returns which of the next
    candidates survive the grasps kept so far and the better ones of their own block. Fed the
    whole score order in any cut into blocks, it keeps exactly what nms_indices keeps, so a
    caller that filters the survivors further (the collision check) can stop feeding as soon as
    it has enough."""

    def __init__(self, max_distance: float = SAME_GRASP_DISTANCE, max_angle_deg: float = SAME_GRASP_ANGLE_DEG):
        self.max_d2 = max_distance**2
        self.min_trace = trace_threshold(np.deg2rad(max_angle_deg))
        self.kept_pos, self.kept_cols = np.zeros((0, 3)), np.zeros((0, 9))

    def __len__(self) -> int:
        return len(self.kept_pos)

    def keep(self, positions: np.ndarray, rotations: np.ndarray, limit: int | None = None) -> np.ndarray:
        """Indices into this block (best first, as given) of the survivors, at most `limit`."""
        bpos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        # Rotation columns, flattened: tr(R_a R_bᵀ) per column is a dot product of these.
        bcols = np.asarray(rotations, dtype=np.float64).transpose(0, 2, 1).reshape(-1, 9)
        alive = np.ones(len(bpos), dtype=bool)
        for k0 in range(0, len(self.kept_pos), 4096):  # against all grasps kept in earlier blocks
            sl = slice(k0, k0 + 4096)
            alive &= ~_similar(self.kept_pos[sl], self.kept_cols[sl], bpos, bcols, self.max_d2, self.min_trace).any(0)
        live = np.flatnonzero(alive)  # the greedy loop runs over these only
        inside = _similar(bpos[live], bcols[live], bpos[live], bcols[live], self.max_d2, self.min_trace)
        suppressed = np.zeros(len(live), dtype=bool)
        new: list[int] = []
        limit = len(live) if limit is None else limit
        i = 0
        while len(new) < limit and i < len(live):
            i += int(np.argmin(suppressed[i:]))
            if suppressed[i]:
                break
            new.append(i)
            suppressed[i + 1 :] |= inside[i, i + 1 :]
            i += 1
        chosen = live[np.asarray(new, dtype=np.int64)]
        self.kept_pos = np.concatenate([self.kept_pos, bpos[chosen]])
        self.kept_cols = np.concatenate([self.kept_cols, bcols[chosen]])
        return chosen


def nms_indices(
    positions: np.ndarray,
    rotations: np.ndarray,
    scores: np.ndarray,
    max_distance: float = SAME_GRASP_DISTANCE,
    max_angle_deg: float = SAME_GRASP_ANGLE_DEG,
    max_keep: int | None = None,
    block: int = 128,
) -> np.ndarray:
    """Indices of the kept grasps, best first (ties in score: the lower index first)."""
    scores = np.asarray(scores)
    limit = len(scores) if max_keep is None else max_keep
    order, rest = best_first(scores, max(4096, 16 * limit) if max_keep is not None else len(scores))
    positions, rotations = np.asarray(positions), np.asarray(rotations)  # read as float64 block by block
    nms = GreedyNMS(max_distance, max_angle_deg)
    keep: list[int] = []
    start = 0
    while len(keep) < limit:
        if start >= len(order):
            if rest is None:
                break
            order, rest = np.concatenate([order, rest()]), None  # the head ran out: order the others too
            continue
        # Gather lazily, block by block: top-k rarely looks past the first blocks.
        idx = order[start : start + block]
        keep.extend((start + nms.keep(positions[idx], rotations[idx], limit - len(keep))).tolist())
        start += block
    return order[np.asarray(keep, dtype=np.int64)]


def grasp_nms(
    grasps: Grasps,
    max_distance: float = SAME_GRASP_DISTANCE,
    max_angle_deg: float = SAME_GRASP_ANGLE_DEG,
    max_keep: int | None = None,
) -> Grasps:
    """The kept grasps, best first."""
    if len(grasps) == 0:
        return grasps
    return grasps[nms_indices(grasps.position, grasps.rotation, grasps.score, max_distance, max_angle_deg, max_keep)]
