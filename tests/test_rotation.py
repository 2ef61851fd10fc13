"""The forward-only rotation helpers against roma's implementations."""

from __future__ import annotations

import roma
import torch

from mono3r.geometry.rotation import nearest_rotation, rotvec_to_matrix, skew


def test_skew_is_the_cross_product():
    g = torch.Generator().manual_seed(0)
    v, y = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close((skew(v) @ y[..., None])[..., 0], torch.linalg.cross(v, y))


def test_rotvec_to_matrix_matches_roma_at_all_angles():
    g = torch.Generator().manual_seed(1)
    axis = torch.nn.functional.normalize(torch.randn(7, 3, generator=g, dtype=torch.float64), dim=-1)
    angles = torch.tensor([0.0, 1e-9, 1e-5, 9e-5, 1e-3, 1.0, 3.1], dtype=torch.float64)
    v = axis * angles[:, None]
    R = rotvec_to_matrix(v)
    torch.testing.assert_close(R, roma.rotvec_to_rotmat(v), atol=1e-12, rtol=0)
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(7, 3, 3))
    # float32 batches of shape (..., 3) keep their leading dimensions
    assert rotvec_to_matrix(v.float().view(7, 1, 3)).shape == (7, 1, 3, 3)


def test_nearest_rotation_matches_roma_and_is_proper():
    g = torch.Generator().manual_seed(2)
    m = torch.randn(64, 3, 3, generator=g, dtype=torch.float64)
    m[0] = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))  # a reflection: det must be fixed
    R = nearest_rotation(m)
    torch.testing.assert_close(R, roma.special_procrustes(m, method="svd"), atol=1e-10, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(64, dtype=torch.float64))
    # a rotation is its own nearest rotation
    Q = roma.random_rotmat(8, dtype=torch.float64)
    torch.testing.assert_close(nearest_rotation(Q), Q)


def test_nearest_rotation_of_half_precision_input_is_solved_in_float32():
    m = roma.random_rotmat(4, dtype=torch.float32) * 2.0
    for dtype in (torch.bfloat16, torch.float16):
        R = nearest_rotation(m.to(dtype))
        assert R.dtype == dtype
        torch.testing.assert_close(R.float(), nearest_rotation(m.to(dtype).float()).to(dtype).float())


def test_nearest_rotation_under_bf16_autocast():
    m = roma.random_rotmat(3, dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        R = nearest_rotation(m)
    torch.testing.assert_close(R, m, atol=1e-5, rtol=0)
