"""The paper's grasp AP and rate statistics (numpy only).

AP: take the detector's grasps after NMS ranked by score, keep the top 10; a grasp is
a true positive when some ground-truth grasp lies within 2 cm and within the rotation threshold
in d (symmetric). AP = mean over k = 1..K of precision@k, dividing by k even when fewer than k
grasps came back. AP_H uses 5°, AP_E 10°.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import SAME_GRASP_ANGLE_DEG, SAME_GRASP_DISTANCE, Grasps, within_pose_threshold

AP_H = {"max_distance": SAME_GRASP_DISTANCE, "max_angle_deg": SAME_GRASP_ANGLE_DEG}
AP_E = {"max_distance": SAME_GRASP_DISTANCE, "max_angle_deg": 10.0}


def true_positives(
    detections: Grasps, ground_truth: Grasps, max_distance: float, max_angle_deg: float, chunk: int = 2048
) -> np.ndarray:
    """(N,) bool per detection: matched by at least one ground-truth grasp."""
    tp = np.zeros(len(detections), dtype=bool)
    if len(detections) == 0 or len(ground_truth) == 0:
        return tp
    max_d = np.deg2rad(max_angle_deg)
    for start in range(0, len(ground_truth), chunk):
        gt = ground_truth[slice(start, start + chunk)]
        tp |= within_pose_threshold(
            detections.position, detections.rotation, gt.position, gt.rotation, max_distance, max_d
        ).any(1)
    return tp


def ranked_top(detections: Grasps, top: int = 10) -> Grasps:
    """The detections AP scores: the `top` best by score."""
    return detections.sorted_by_score()[:top] if len(detections) else detections


def ap_of_hits(hits: np.ndarray, top: int = 10) -> float:
    """AP of ranked detections whose true positives are `hits` (best first): the mean over k = 1..top
    of precision@k, dividing by k even when fewer than k came back."""
    padded = np.zeros(top)
    padded[: len(hits)] = np.asarray(hits, dtype=bool)[:top]
    return float(np.mean(np.cumsum(padded) / np.arange(1, top + 1)))


def average_precision(
    detections: Grasps, ground_truth: Grasps, max_distance: float, max_angle_deg: float, top: int = 10
) -> float:
    """The paper's AP for one cloud; detections need not be sorted (they are ranked here)."""
    ranked = ranked_top(detections, top)
    return ap_of_hits(true_positives(ranked, ground_truth, max_distance, max_angle_deg), top)


def ap_h_e(detections: Grasps, ground_truth: Grasps, top: int = 10) -> tuple[float, float]:
    """(AP_H, AP_E) for one cloud."""
    return average_precision(detections, ground_truth, top=top, **AP_H), average_precision(
        detections, ground_truth, top=top, **AP_E
    )


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval of a binomial rate; (0, 1) when there are no trials.

    lower <= successes / trials <= upper always: in floating point the bound for k = 0 or k = n can
    land a rounding error on the wrong side of the rate (10/10 gave 0.9999999999999999), so the
    bounds are clamped to the rate."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return float(min(p, max(0.0, centre - half))), float(max(p, min(1.0, centre + half)))


@dataclass(frozen=True)
class Rate:
    successes: int
    trials: int

    @property
    def value(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.trials)

    def to_dict(self) -> dict:
        lo, hi = self.interval
        return {"successes": self.successes, "trials": self.trials, "rate": self.value, "ci95": [lo, hi]}

    def __str__(self) -> str:
        lo, hi = self.interval
        return f"{self.value:.1%} ({self.successes}/{self.trials}, 95% CI {lo:.1%}-{hi:.1%})"
