"""Losses are minimal at the ground truth and grow away from it; one pose convention throughout."""

import numpy as np
import pytest
import torch

from viewbridge import geometry
from viewbridge.losses import cell_index, height_loss, matching_loss, vce_loss
from viewbridge.matches import pixel_pairs, top_matches
from viewbridge.model.bev import SurfaceModel, voxel_references
from viewbridge.model.config import PRE_FG2_ENCODER, ModelConfig
from viewbridge.model.deformable import sample_points
from viewbridge.model.viewbridge import ViewBridge, predicted_camera

TINY = ModelConfig(**PRE_FG2_ENCODER, ffn_dim=0, bev_n=9, layers=1, d_model=16, heads=2, points=2, desc_dim=16,
                   refiner_channels=2, refiner_hidden=16, matches=64, feature_dim=8)


def _pose(yaw, cam):
    r, t = geometry.pose_from_camera(np.array(cam, dtype=float), yaw)
    return torch.tensor(r, dtype=torch.float32)[None], torch.tensor(t, dtype=torch.float32)[None]


def test_vce_zero_at_truth_and_grows():
    r, t = _pose(30.0, (3.0, -4.0))
    g = torch.Generator().manual_seed(0)
    assert float(vce_loss(r, t, r, t, generator=g)) == pytest.approx(0.0, abs=1e-6)
    errors = [float(vce_loss(*_pose(30.0, (3.0 + d, -4.0)), r, t, generator=g)) for d in (0.5, 1, 2, 4)]
    assert errors == sorted(errors) and errors[0] > 0
    rotated = [float(vce_loss(*_pose(30.0 + a, (3.0, -4.0)), r, t, generator=g)) for a in (1, 5, 20)]
    assert rotated == sorted(rotated) and rotated[0] > 0


def _perfect_similarity(cfg, r, t, sharp=50.0):
    grid = torch.tensor(geometry.bev_grid(cfg.bev_n, cfg.extent_m), dtype=torch.float32).view(-1, 2)
    p = torch.einsum("ji,kj->ki", r[0], grid - t[0])  # the satellite point of every ground cell
    j, inside = cell_index(p, cfg.bev_n, cfg.extent_m)
    s = torch.zeros(1, grid.shape[0], grid.shape[0])
    rows = torch.arange(grid.shape[0])[inside]
    s[0, rows, j[inside]] = sharp
    return s, grid


@pytest.mark.parametrize("yaw", [0.0, 90.0, 180.0, -90.0])  # yaws that map grid cells onto grid cells
def test_matching_loss_is_minimal_for_the_true_correspondences(yaw):
    spacing = TINY.extent_m / (TINY.bev_n - 1)
    r, t = _pose(yaw, (2 * spacing, -spacing))  # on the grid: correspondences are exact cells
    s, grid = _perfect_similarity(TINY, r, t)
    g = torch.Generator().manual_seed(0)
    good, _ = matching_loss(s, grid, r, t, TINY.bev_n, TINY.extent_m, 256, g)
    shifted, _ = matching_loss(s, grid, *_pose(yaw, (3 * spacing, -spacing)), TINY.bev_n, TINY.extent_m, 256, g)
    assert float(good) < 0.05 < float(shifted)


def test_match_anchors_are_the_sampled_matches_each_cell_once():
    """FG2's InfoNCE: the sampled matches are the anchors, mapped with the true pose, de-duplicated."""
    spacing = TINY.extent_m / (TINY.bev_n - 1)
    r, t = _pose(90.0, (spacing, 0.0))
    grid = torch.tensor(geometry.bev_grid(TINY.bev_n, TINY.extent_m), dtype=torch.float32).view(-1, 2)
    s = torch.randn(1, grid.shape[0], grid.shape[0], generator=torch.Generator().manual_seed(3))
    gi, si = torch.tensor([[40, 40, 40, 41]]), torch.tensor([[30, 30, 31, 31]])
    loss, _ = matching_loss(s, grid, r, t, TINY.bev_n, TINY.extent_m, anchors=(gi, si))

    def nll(anchor_cells, ground_anchor: bool) -> float:
        terms = []
        for a in anchor_cells:
            if ground_anchor:  # the true satellite cell of ground cell a: p = R^T (q - t)
                j, ok = cell_index(r[0].T @ (grid[a] - t[0]), TINY.bev_n, TINY.extent_m)
                row = s[0, a].log_softmax(0)
            else:  # the true ground cell of satellite cell a: q = R p + t
                j, ok = cell_index(r[0] @ grid[a] + t[0], TINY.bev_n, TINY.extent_m)
                row = s[0, :, a].log_softmax(0)
            if ok:
                terms.append(-float(row[j]))
        return float(np.mean(terms))

    expected = 0.5 * (nll([40, 41], True) + nll([30, 31], False))  # duplicates count once
    assert float(loss) == pytest.approx(expected, rel=1e-5)


def test_height_loss_zero_when_heights_agree():
    r, t = _pose(0.0, (0.0, 0.0))
    s, grid = _perfect_similarity(TINY, r, t)
    g = torch.Generator().manual_seed(0)
    _, pairs = matching_loss(s, grid, r, t, TINY.bev_n, TINY.extent_m, 64, g)
    flat = torch.full((1, 32, 32), -3.0)
    grd = torch.full((1, grid.shape[0]), -3.0)
    gsd, size = torch.tensor([0.3]), torch.tensor([256])
    assert float(height_loss(grd, flat, pairs, gsd, size)) == pytest.approx(0.0, abs=1e-6)
    assert float(height_loss(grd + 5, flat, pairs, gsd, size)) == pytest.approx(5 / 100, rel=1e-4)


def test_voxels_project_where_geometry_says():
    refs, z = voxel_references(TINY)
    grid = geometry.bev_grid(TINY.bev_n, TINY.extent_m).reshape(-1, 2)
    k = int(np.argmax((grid[:, 0] == 0) & (grid[:, 1] > 0)))  # a cell due north of the camera
    assert float(refs[k, 0, 0]) == pytest.approx(0.5)  # north: the centre column
    below, above = refs[k, 0, 1], refs[k, -1, 1]  # z = -10 projects below the horizon
    assert below > 0.5 > above
    k_east = int(np.argmax((grid[:, 1] == 0) & (grid[:, 0] > 0)))
    assert float(refs[k_east, 0, 0]) == pytest.approx(0.75)


def test_panorama_sampling_wraps_around_the_seam():
    value = torch.arange(8, dtype=torch.float32).view(1, 1, 1, 8)
    left = sample_points(value, torch.tensor([[[[0.0, 0.5]]]]), wrap_x=True)
    assert float(left) == pytest.approx((0 + 7) / 2)  # halfway between the last and first column
    assert float(sample_points(value, torch.tensor([[[[1.0 + 1 / 16, 0.5]]]]), wrap_x=True)) == 0.0


@pytest.mark.parametrize("mode", ["accumulated", "weighted", "max", "fg2"])
def test_surface_model_modes(mode):
    z = torch.linspace(-10, 10, 11)
    model = SurfaceModel(4, mode, z)
    feats = torch.randn(2, 5, 11, 4, requires_grad=True)
    fused, height = model(feats)
    assert fused.shape == (2, 5, 4) and height.shape == (2, 5)
    assert float(height.detach().min()) >= -10 and float(height.detach().max()) <= 10
    fused.sum().backward()
    assert feats.grad is not None and torch.isfinite(feats.grad).all()


def test_model_runs_and_pose_convention_matches_labels():
    torch.manual_seed(0)
    model = ViewBridge(TINY)
    grd, sat = torch.randn(2, 6, 12, 8), torch.randn(2, 7, 7, 8)
    out = model(grd, sat, torch.tensor([0.3, 0.3]), torch.tensor([256, 256]))
    assert out["probs"].shape == (2, 81, 81) and out["R"].shape == (2, 2, 2)
    assert float(out["probs"].sum(-1).max()) <= 1 + 1e-5  # dual softmax with dustbins
    r, t = _pose(-70.0, (5.0, 2.0))
    cam, yaw = predicted_camera(r, t)
    np.testing.assert_allclose(cam[0].numpy(), [5.0, 2.0], atol=1e-5)
    assert float(yaw) == pytest.approx(-70.0, abs=1e-4)
    meta = {"pano_width": 512, "pano_height": 256, "sat_size": 256, "gsd": 0.3}
    ground, sat_cell, score = top_matches(out["probs"][0].detach().numpy(), 10)
    gxy, sxy = pixel_pairs(ground, sat_cell, out["grd_height"][0].detach().numpy(), TINY.bev_n, TINY.extent_m,
                           (meta["pano_width"], meta["pano_height"]), meta["sat_size"], meta["gsd"])
    assert gxy.shape == (10, 2) and sxy.shape == (10, 2) and np.all(np.diff(score) <= 0)
    assert np.all((gxy[:, 0] >= 0) & (gxy[:, 0] < 512)) and np.all((sxy >= 0) & (sxy <= 256))


@pytest.mark.parametrize("flags", [dict(refiner=False), dict(refiner_local=False), dict(refiner_global=False),
                                   dict(refiner_gate=False), dict(surface="max")])
def test_ablation_switches_build_and_run(flags):
    cfg = ModelConfig(**{**TINY.__dict__, **flags})
    out = ViewBridge(cfg)(torch.randn(1, 6, 12, 8), torch.randn(1, 7, 7, 8), torch.tensor([0.3]),
                          torch.tensor([256]))
    assert torch.isfinite(out["t"]).all()


@pytest.mark.parametrize("yaw", [0.0, 37.0, -150.0])
def test_satellite_jitter_keeps_every_ground_point_on_the_same_crop_point(yaw):
    """Jittered labels: a ground point maps to the same crop point, now relative to the moved grid."""
    from viewbridge.train import jitter_satellite

    r, t = _pose(yaw, (4.0, -7.0))
    moved = jitter_satellite({"R": r.repeat(5, 1, 1), "t": t.repeat(5, 1)}, 10.0, torch.Generator().manual_seed(0))
    shift = moved["sat_shift_m"]
    assert shift.abs().max() <= 10.0 and shift.abs().max() > 1.0
    q = torch.randn(5, 20, 2) * 20
    on_crop = torch.einsum("bji,bkj->bki", r.repeat(5, 1, 1), q - t[:, None])
    on_moved_grid = torch.einsum("bji,bkj->bki", moved["R"], q - moved["t"][:, None])
    assert torch.allclose(on_moved_grid + shift[:, None], on_crop, atol=1e-4)


def test_satellite_bev_on_a_grid_moved_by_whole_cells_equals_the_neighbouring_cells():
    torch.manual_seed(0)
    model = ViewBridge(TINY).eval()
    n, spacing = TINY.bev_n, TINY.extent_m / (TINY.bev_n - 1)
    tokens = torch.randn(1, 12, 12, TINY.feature_dim)
    gsd, size = torch.tensor([0.5]), torch.tensor([200])
    with torch.no_grad():
        centred = model.satellite(tokens, gsd, size).view(n, n, -1)
        moved = model.satellite(tokens, gsd, size, torch.tensor([[2 * spacing, -spacing]])).view(n, n, -1)
    # two cells east and one south: row + 1, column + 2 (row 0 is north)
    assert torch.allclose(moved[:-1, :-2], centred[1:, 2:], atol=1e-5)


def test_pairs_with_off_crop_satellite_cells_leave_the_matching_loss():
    r, t = _pose(0.0, (0.0, 0.0))
    s, grid = _perfect_similarity(TINY, r, t)
    off_crop = grid[:, 0] > 10.0  # say a jittered grid left the crop east of 10 m
    corrupted = s.clone()
    corrupted[0, :, off_crop] = 0.0  # whatever the model says about those cells
    valid = ~off_crop[None]

    def loss(sim, mask):
        return float(matching_loss(sim, grid, r, t, TINY.bev_n, TINY.extent_m, 256,
                                   torch.Generator().manual_seed(0), mask)[0])

    assert loss(corrupted, valid) == pytest.approx(loss(s, valid), abs=1e-6)
    assert loss(corrupted, None) > loss(s, None) + 1.0


def test_draws_are_without_replacement_and_the_test_time_draw_is_seeded(monkeypatch):
    """FG2's ``torch.multinomial`` draws without replacement: no match, RANSAC pair or InfoNCE anchor
    repeats within a draw. The test-time draw (multinomial, FG2's default) repeats exactly for a seed."""
    from viewbridge.losses import _sample_cells
    from viewbridge.model.pose import ransac

    torch.manual_seed(0)
    model = ViewBridge(TINY).eval()
    grd, sat = torch.randn(2, 6, 12, 8), torch.randn(2, 7, 7, 8)
    args = (grd, sat, torch.tensor([0.3, 0.3]), torch.tensor([256, 256]))

    def run(seed, **kw):
        with torch.no_grad():
            return model(*args, generator=torch.Generator().manual_seed(seed), **kw)

    for kw in ({"sample_matches": True}, {}):
        out = run(0, **kw)
        pairs = out["match_grd"] * 81 + out["match_sat"]
        assert all(len(set(row.tolist())) == TINY.matches for row in pairs), kw  # 64 distinct pairs each
    a, b, c = run(3), run(3), run(4)
    assert torch.equal(a["R"], b["R"]) and torch.equal(a["t"], b["t"]) and torch.equal(a["match_sat"], b["match_sat"])
    assert not torch.equal(a["match_sat"], c["match_sat"])
    topk = ViewBridge(ModelConfig(**{**TINY.__dict__, "eval_matches": "topk"}))
    topk.load_state_dict(model.state_dict())
    with torch.no_grad():
        ranked = topk(*args)
    flat = ranked["probs"].reshape(2, -1)
    assert torch.equal(torch.gather(flat, 1, ranked["match_grd"] * 81 + ranked["match_sat"]),
                       flat.topk(TINY.matches, dim=1).values)
    cells = _sample_cells(3, 81, 64, torch.Generator().manual_seed(0), "cpu")
    assert cells.shape == (3, 64) and all(len(set(row.tolist())) == 64 for row in cells)
    p = torch.randn(1, 300, 2)
    seen = []
    gen = torch.Generator().manual_seed(0)
    original = torch.multinomial

    def spy(*a, **k):
        out = original(*a, **k)
        seen.append(out)
        return out

    monkeypatch.setattr(torch, "multinomial", spy)
    ransac(p, p + 1.0, torch.rand(1, 300), iterations=4, sample=50, generator=gen)
    assert seen and all(len(set(row.tolist())) == row.numel() for row in seen[0])


def test_fg2_layer_fusion_and_scalar_dustbin_by_hand():
    """FG2's cross_attention: softmax weights over the height layers fuse the features and the argmax
    layer is the height. FG2's dustbin: one score for every bin entry and the corner."""
    from viewbridge.model.simrefiner import SimRefiner

    z = torch.tensor([-1.0, 0.0, 2.0])
    model = SurfaceModel(2, "fg2", z)
    with torch.no_grad():
        model.score.weight.copy_(torch.tensor([[1.0, 0.0]]))
        model.score.bias.zero_()
    feats = torch.tensor([[[[0.0, 1.0], [1.0, 2.0], [3.0, -1.0]]]])  # scores 0, 1, 3 (first channel)
    fused, height = model(feats)
    w = np.exp([0.0, 1.0, 3.0]) / np.exp([0.0, 1.0, 3.0]).sum()
    np.testing.assert_allclose(fused[0, 0].detach().numpy(), w @ np.array([[0.0, 1.0], [1.0, 2.0], [3.0, -1.0]]),
                               rtol=1e-5)
    assert float(height[0, 0]) == 2.0  # the argmax layer's height, not the weighted mean
    cfg = ModelConfig(**{**TINY.__dict__, "bev_n": 2, "refiner": False, "dustbin": "scalar"})
    refiner = SimRefiner(cfg)
    assert [n for n, _ in refiner.named_parameters()] == ["bin_score"]
    with torch.no_grad():
        refiner.bin_score.fill_(0.5)
    s = torch.tensor([[[1.0, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]])
    full = np.full((5, 5), 0.5)
    full[:4, :4] = s[0].numpy()
    expected = (np.exp(full) / np.exp(full).sum(1, keepdims=True)) * (np.exp(full) / np.exp(full).sum(0, keepdims=True))
    np.testing.assert_allclose(refiner(s)[0].detach().numpy(), expected[:4, :4], rtol=1e-5)
