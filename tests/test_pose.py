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


def _cell_matches(t_true, n=15, extent=71.0, outlier_share=0.3, seed=0):
    """Matches between BEV cells as a model sharing each match over the 2 x 2 cells around the true
    point would give them (bilinear weights), plus random outlier matches; yaw 0."""
    grid = torch.tensor(geometry.bev_grid(n, extent).reshape(-1, 2), dtype=torch.float64)
    spacing = extent / (n - 1)
    q_all, p_all, w_all = [], [], []
    for q in grid:
        p_true = q - t_true
        base = torch.floor((p_true + extent / 2) / spacing) * spacing - extent / 2
        frac = (p_true - base) / spacing
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
            w = (frac[0] if dx else 1 - frac[0]) * (frac[1] if dy else 1 - frac[1])
            q_all.append(q)
            p_all.append(base + torch.tensor([dx, dy], dtype=torch.float64) * spacing)
            w_all.append(w)
    g = torch.Generator().manual_seed(seed)
    k = int(len(q_all) * outlier_share)
    q_all += list(grid[torch.randint(0, len(grid), (k,), generator=g)])
    p_all += list(grid[torch.randint(0, len(grid), (k,), generator=g)])
    w_all += list(torch.rand(k, generator=g, dtype=torch.float64) * 0.5)
    return (torch.stack(p_all)[None], torch.stack(q_all)[None], torch.stack(w_all)[None].double(), spacing)


def test_ransac_threshold_of_more_than_a_cell_keeps_sub_cell_precision():
    """The paper's 2.5 m is 1.4 cells of its 1.78 m grid; on a coarse grid a threshold below one
    cell keeps only one of the cells a match is shared over, and the pose snaps to the grid."""
    t_true = torch.tensor([1.9, -1.2], dtype=torch.float64)
    p, q, w, spacing = _cell_matches(t_true)
    r_known = torch.eye(2, dtype=torch.float64)[None]
    errors = {}
    for threshold in (2.5, 1.4 * spacing):
        g = torch.Generator().manual_seed(0)
        _, t_hat = ransac(p, q, w, sample=256, threshold=threshold, generator=g, r_known=r_known)
        errors[threshold] = float((t_hat[0] - t_true).norm())
    assert errors[1.4 * spacing] < 0.3, errors
    assert errors[2.5] > 1.0, errors


def test_fg2_and_camera_errors_by_hand_with_a_rotated_pose():
    """Ours |c_hat - c| against FG2's |t_hat - t|, for q = R p + t and c = -R^T t. True: heading 0,
    camera (3, 4) m, so t = (-3, -4). Predicted: the right camera at heading 90 deg, then the right
    heading with the camera 1 m east."""
    from viewbridge.evaluate import localization_errors

    def pose(cam, yaw):
        r, t = geometry.pose_from_camera(np.array([cam], float), np.array([yaw], float))
        return torch.tensor(r, dtype=torch.float32), torch.tensor(t, dtype=torch.float32)

    r, t = pose((3.0, 4.0), 0.0)
    assert torch.allclose(t, torch.tensor([[-3.0, -4.0]]))
    ours, fg2 = localization_errors(*pose((3.0, 4.0), 90.0), r, t)
    assert float(ours) == pytest.approx(0.0, abs=1e-5)
    assert float(fg2) == pytest.approx(5 * 2 ** 0.5, abs=1e-4)  # |(I - R_90) c| = |c| * sqrt(2)
    ours, fg2 = localization_errors(*pose((4.0, 4.0), 0.0), r, t)
    assert float(ours) == pytest.approx(1.0, abs=1e-5) and float(fg2) == pytest.approx(1.0, abs=1e-5)
