"""Weighted Procrustes and RANSAC recover known 2-D rigid transforms; conventions agree."""

import numpy as np
import pytest
import torch

from viewbridge import geometry
from viewbridge.model.pose import ransac, rotation_matrix, weighted_procrustes, weighted_translation


def _problem(yaw_deg, camera, n=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(1, n, 2, generator=g, dtype=torch.float64) * 60 - 30
    r, t = geometry.pose_from_camera(np.array(camera), yaw_deg)
    q = p @ torch.tensor(r).T + torch.tensor(t)
    return p, q, torch.tensor(r), torch.tensor(t)


@pytest.mark.parametrize("yaw", [-179.0, -90.0, -12.5, 0.0, 33.0, 91.0, 180.0])
def test_procrustes_recovers_exact_transform_across_the_circle(yaw):
    p, q, r, t = _problem(yaw, (4.0, -7.0))
    w = torch.rand(1, p.shape[1], dtype=torch.float64) + 0.1
    r_hat, t_hat = weighted_procrustes(p, q, w)
    torch.testing.assert_close(r_hat[0], r, atol=1e-9, rtol=0)
    torch.testing.assert_close(t_hat[0], t, atol=1e-9, rtol=0)
    cam, yaw_hat = geometry.camera_from_pose(r_hat[0].numpy(), t_hat[0].numpy())
    assert geometry.angular_error_deg(yaw_hat, yaw) < 1e-7
    np.testing.assert_allclose(cam, [4.0, -7.0], atol=1e-9)


def test_procrustes_matches_geometry_rotation():
    for yaw in np.linspace(-180, 180, 13):
        np.testing.assert_allclose(rotation_matrix(torch.tensor(np.radians(yaw))).numpy(),
                                   geometry.rotation(yaw), atol=1e-12)


def test_procrustes_degenerate_inputs_are_handled():
    p = torch.zeros(1, 5, 2, dtype=torch.float64)
    q = torch.full((1, 5, 2), 3.0, dtype=torch.float64)
    r, t = weighted_procrustes(p, q, torch.ones(1, 5, dtype=torch.float64))
    assert torch.isfinite(r).all() and torch.allclose(t, torch.tensor([[3.0, 3.0]], dtype=torch.float64))
    line = torch.tensor([[[0.0, 0], [1, 0], [2, 0]]], dtype=torch.float64)  # rank 1: collinear
    rot = rotation_matrix(torch.tensor(0.7, dtype=torch.float64))
    r, t = weighted_procrustes(line, line @ rot.T, torch.ones(1, 3, dtype=torch.float64))
    torch.testing.assert_close(r[0], rot)
    r, t = weighted_procrustes(line, line, torch.zeros(1, 3, dtype=torch.float64))
    assert torch.isfinite(r).all() and torch.isfinite(t).all()


def test_ransac_recovers_the_transform_with_half_outliers():
    p, q, r, t = _problem(57.0, (-3.0, 9.0), n=400, seed=1)
    g = torch.Generator().manual_seed(0)
    outliers = torch.rand(p.shape[1], generator=g) < 0.5
    q = q.clone()
    q[0, outliers] = torch.rand(int(outliers.sum()), 2, generator=g, dtype=torch.float64) * 80 - 40
    w = torch.ones(1, p.shape[1], dtype=torch.float64)
    r_plain, t_plain = weighted_procrustes(p, q, w)
    assert (t_plain[0] - t).norm() > 1.0  # plain least squares is pulled away by the outliers
    for sample in (8, 256):  # 256: the paper's pairs per iteration
        r_hat, t_hat = ransac(p, q, w, iterations=100, sample=sample, threshold=2.5, generator=g)
        torch.testing.assert_close(r_hat[0], r, atol=1e-6, rtol=0)
        torch.testing.assert_close(t_hat[0], t, atol=1e-6, rtol=0)


def test_known_orientation_solves_translation_only():
    p, q, r, t = _problem(40.0, (6.0, 1.5))
    w = torch.ones(1, p.shape[1], dtype=torch.float64)
    r_hat, t_hat = weighted_translation(p, q, w, r[None])
    torch.testing.assert_close(t_hat[0], t, atol=1e-9, rtol=0)
    g = torch.Generator().manual_seed(0)
    q_noisy = q.clone()
    q_noisy[0, :100] = torch.rand(100, 2, generator=g, dtype=torch.float64) * 80 - 40  # half outliers
    r_hat, t_hat = ransac(p, q_noisy, w, sample=8, generator=g, r_known=r[None])
    torch.testing.assert_close(r_hat[0], r, atol=0, rtol=0)
    torch.testing.assert_close(t_hat[0], t, atol=1e-9, rtol=0)
