"""Decoding of the coarse-to-fine (C2F) grasp representation of model.c2f_encoding, in torch.

The rotation loss is taken through these functions and inference uses the same ones, so training
and the Detector decode alike; `decode_volume` turns a whole network output into grasps.
"""

from __future__ import annotations

import numpy as np
import torch

from .c2f_encoding import translation_scale
from .gripper import DEFAULT_GRIPPER, GripperSpec


def euler_to_matrix_torch(rx: torch.Tensor, ry: torch.Tensor, rz: torch.Tensor) -> torch.Tensor:
    """Differentiable twin of model.geometry.euler_to_matrix (R = Rz Ry Rx), (...,) -> (..., 3, 3).

    Kept in torch because the rotation loss is taken through it; tests check it against numpy.
    """
    cx, sx, cy, sy, cz, sz = torch.cos(rx), torch.sin(rx), torch.cos(ry), torch.sin(ry), torch.cos(rz), torch.sin(rz)
    entries = [
        *(cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx),
        *(sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx),
        *(-sy, cy * sx, cy * cx),
    ]
    # Written into one tensor (autograd tracks the slice copies): stacking rows, then the rows,
    # took most of decode_volume's time.
    shape = torch.broadcast_shapes(rx.shape, ry.shape, rz.shape)
    out = cx.new_empty((*shape, 3, 3))
    for n, entry in enumerate(entries):
        out[..., n // 3, n % 3] = entry
    return out


def decode_rotation(
    vec: torch.Tensor, i: torch.Tensor, j: torch.Tensor, grid: tuple[int, int], cos_roll: bool = True
) -> torch.Tensor:
    """Rotations (..., 3, 3) from 8-vectors (..., 8) at cells (i, j) (integer tensors, broadcastable)."""
    ny, nz = grid
    ry = -np.pi / 2 + (i + 0.5 + vec[..., 4]) * (np.pi / ny)
    rz = -np.pi + (j + 0.5 + vec[..., 5]) * (2 * np.pi / nz)
    rx = torch.atan2(vec[..., 7], vec[..., 6]) / 2 if cos_roll else vec[..., 6] * (np.pi / 2)
    return euler_to_matrix_torch(rx, ry, rz)


def decode_translation(vec: torch.Tensor, points: torch.Tensor, gripper: GripperSpec = DEFAULT_GRIPPER) -> torch.Tensor:
    return points + vec[..., 1:4] * translation_scale(gripper)


def decode_volume(
    volume: torch.Tensor, points: torch.Tensor, gripper: GripperSpec = DEFAULT_GRIPPER, cos_roll: bool = True
):
    """Every cell of a (B, M, Ny, Nz, 8) volume -> (positions (B, K, 3), rotations (B, K, 3, 3),
    scores (B, K)) with K = M·Ny·Nz; `points` (B, M, 3) are the grasp points. Scores are sigmoid(c)."""
    b, m, ny, nz, _ = volume.shape
    volume = volume.float()
    i = torch.arange(ny, device=volume.device).view(1, 1, ny, 1)
    j = torch.arange(nz, device=volume.device).view(1, 1, 1, nz)
    rot = decode_rotation(volume, i, j, (ny, nz), cos_roll)
    pos = decode_translation(volume, points[:, :, None, None, :].float(), gripper)
    return pos.reshape(b, -1, 3), rot.reshape(b, -1, 3, 3), torch.sigmoid(volume[..., 0]).reshape(b, -1)
