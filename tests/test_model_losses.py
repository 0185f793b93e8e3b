"""Each GDN loss is zero at its target and positive away from it (model.losses)."""

import numpy as np
import pytest
import torch

from model.c2f import euler_to_matrix_torch
from model.c2f_encoding import assign_targets
from model.geometry import Grasps
from model.losses import focal_loss, gdn_loss, symmetric_frobenius

GRID = (6, 5)


def targets(cos_roll=True):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.02, 0.02, (16, 3))
    angles = np.stack([rng.uniform(-np.pi, np.pi, 40), rng.uniform(-1.4, 1.4, 40), rng.uniform(-np.pi, np.pi, 40)], -1)
    grasps = Grasps.from_euler(rng.uniform(-0.01, 0.01, (40, 3)), angles, 0.05)
    t, p = assign_targets(pts, grasps, GRID, cos_roll=cos_roll)
    assert p.sum() > 10
    return torch.from_numpy(t)[None], torch.from_numpy(p)[None]


def perfect_volume(target, positive):
    vol = target.clone()
    vol[..., 0] = torch.where(positive, 40.0, -40.0)  # confidence logits at (numerically) 1 and 0
    return vol


@pytest.mark.parametrize("cos_roll", [True, False])
def test_losses_zero_at_target_positive_away(cos_roll):
    target, positive = targets(cos_roll)
    vol = perfect_volume(target, positive)
    at = gdn_loss(vol, target, positive, GRID, cos_roll)
    for name in ("focal", "rotation", "translation", "total"):
        assert float(at[name]) < 1e-5, name
    rng = torch.Generator().manual_seed(0)
    for name, channels in (("focal", [0]), ("translation", [1, 2, 3]), ("rotation", [4, 5, 6, 7])):
        away = vol.clone()
        away[..., channels] += 0.3 * torch.randn(away[..., channels].shape, generator=rng)
        if name == "focal":
            away[..., 0] = -away[..., 0]  # confident and wrong
        terms = gdn_loss(away, target, positive, GRID, cos_roll)
        assert float(terms[name]) > 1e-2, name
        assert float(terms["total"]) > 1e-2


def test_rotation_loss_is_symmetric_in_the_roll_flip():
    a = torch.tensor([[0.3, 0.5, -1.0], [1.0, -0.2, 2.0]])
    R = euler_to_matrix_torch(*a.T)
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    assert float(symmetric_frobenius(R, R @ flip).max()) < 1e-5
    other = euler_to_matrix_torch(*(a + 0.1).T)
    assert float(symmetric_frobenius(other, R).min()) > 0.05


def test_focal_loss_gradient_finite_without_positives():
    logits = torch.zeros(2, 4, requires_grad=True)
    loss = focal_loss(logits, torch.zeros(2, 4, dtype=torch.bool))
    loss.backward()
    assert float(loss.detach()) > 0 and torch.isfinite(logits.grad).all()
