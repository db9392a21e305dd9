"""6-D rotation: the one convention used everywhere in this package.

pytorch3d's `matrix_to_rotation_6d`: the first two ROWS of the rotation matrix, flattened
(r00, r01, r02, r10, r11, r12). PH2D stores its wrist and head rotations this way. Back to a
matrix by Gram-Schmidt on those two rows, the third row being their cross product.
(Zhou et al., roma and HaMeR use columns instead; do not mix the two.)

Works on torch tensors and numpy arrays alike, with any leading batch shape.
"""

from __future__ import annotations

import numpy as np
import torch


def matrix_to_rotation_6d(matrix):
    """[..., 3, 3] rotation matrices -> [..., 6] (first two rows)."""
    return matrix[..., :2, :].reshape(*matrix.shape[:-2], 6)


def rotation_6d_to_matrix(d6):
    """[..., 6] -> [..., 3, 3] via Gram-Schmidt; rows b1, b2, b1 x b2."""
    if isinstance(d6, np.ndarray):
        return rotation_6d_to_matrix(torch.from_numpy(d6)).numpy()
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = torch.nn.functional.normalize(b2, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-2)
