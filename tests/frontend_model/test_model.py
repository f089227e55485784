"""Identities of the ring encoder, the gestalt terms and the Gumbel-softmax, on seeded inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from frontend_model import scans
from frontend_model.calibrator import encode_hypotheses, observe
from frontend_model.config import ModelConfig
from frontend_model.model import (
    GPCModel,
    gestalt_terms,
    gumbel_softmax,
    roll_latents,
)

EQUIVARIANCE_TOL = 1e-4  # float32 rounding of a re-ordered sum; measured ~1e-6


def _polar(room, pose, params, bins):
    from synthetic_scans import lidar2d_scan

    return scans.polar_from_lidar2d(lidar2d_scan(room, np.asarray(pose), params), params, bins)


@pytest.mark.parametrize("variant", ["gpc", "no_perceiver"])
@pytest.mark.parametrize("k", [1, 5, 11])
def test_rotation_by_k_sectors_is_cyclic_shift_of_latents(
    variant, k, tiny_model_config, room, lidar2d_params
):
    torch.manual_seed(0)
    cfg = tiny_model_config.model_copy(update={"variant": variant})
    model = GPCModel(config=cfg).eval()
    polar = _polar(room, [0.2, -0.3, 0.5], lidar2d_params, cfg.polar_bins)
    rotated = scans.rotate_polar_bins(polar, k * cfg.bins_per_sector)
    with torch.no_grad():
        z = model.encode_lidar(torch.from_numpy(polar[None]))
        z_rot = model.encode_lidar(torch.from_numpy(rotated[None]))
    assert torch.allclose(roll_latents(z, k), z_rot, atol=EQUIVARIANCE_TOL)
    assert not torch.allclose(z, z_rot, atol=1e-6)  # the latents really depend on the heading


def test_rotating_points_by_a_sector_equals_rolling_the_grid(room, lidar2d_params):
    polar = _polar(room, [0.0, 0.0, 0.3], lidar2d_params, 360)
    moved = scans.transform_polar(polar, np.array([0.0, 0.0, 10 * 2 * np.pi / 360]))[0]
    np.testing.assert_allclose(moved, scans.rotate_polar_bins(polar, 10), atol=1e-4)


def test_operator_matches_encoding_of_transformed_scan(tiny_model_config, room, lidar2d_params):
    """Eq. (14): Z_b o x == encode(transform(scan_b, x)) for x = (R(yaw) u, yaw)."""
    torch.manual_seed(1)
    cfg = tiny_model_config
    model = GPCModel(config=cfg).eval()
    from synthetic_scans import lidar2d_scan

    scan = lidar2d_scan(room, np.array([0.4, 0.1, -1.0]), lidar2d_params)
    obs = observe(scan, lidar2d_params, bins=cfg.polar_bins)
    yaw_bins = np.array([0, 7, 30, 97, 359])
    hyps = np.stack([np.full(5, 0.5), np.full(5, -0.25), yaw_bins], 1).astype(float)
    with torch.no_grad():
        z_op = encode_hypotheses(model, obs, hyps)
        for h, z in zip(hyps, z_op, strict=True):
            yaw = h[2] * 2 * np.pi / cfg.polar_bins
            c, s = np.cos(yaw), np.sin(yaw)
            x = np.array([c * h[0] - s * h[1], s * h[0] + c * h[1], yaw])  # T = (R u, yaw)
            # one re-projection of the raw points
            moved = scans.transform_points(obs.points, x, obs.elevations_rad, cfg.polar_bins)
            z_ref = model.encode_lidar(torch.from_numpy(moved))[0]
            # within-bin rounding of re-projected azimuths can move a point by one bin
            assert (z - z_ref).abs().max() < 0.05
            assert float(model.similarity(z, z_ref)) > 0.999


def test_gestalt_terms_in_unit_interval_and_one_on_identity():
    g = torch.Generator().manual_seed(0)
    za, zb = torch.randn(8, 12, 16, generator=g), torch.randn(8, 12, 16, generator=g) * 3
    t = gestalt_terms(za, zb)
    assert t.shape == (8, 5) and bool(((t >= 0) & (t <= 1)).all())
    same = gestalt_terms(za, za)
    torch.testing.assert_close(same, torch.ones_like(same))
    assert bool((t[:, 1] < same[:, 1]).all())  # eq. (10) similarity is maximal at g(Z, Z)


def test_gestalt_terms_on_hand_made_latents():
    e = 4
    za = torch.zeros(4, e)
    za[:, 0] = 1.0  # every query (1, 0, 0, 0)
    zb = za.clone()
    zb[:, 0] = -1.0  # every query opposite
    t = gestalt_terms(za, zb)
    # proximity exp(-|2| / sqrt(4)) = exp(-1); similarity (1 + cos pi) / 2 = 0
    torch.testing.assert_close(t[0], torch.tensor(float(np.exp(-1.0))), atol=1e-5, rtol=0)
    torch.testing.assert_close(t[1], torch.tensor(0.0), atol=1e-6, rtol=0)
    # both arrays are constant rings: equal continuity, closure and symmetry
    torch.testing.assert_close(t[2:], torch.ones(3))
    zc = za.clone()
    zc[-1] = torch.tensor([0.0, 2.0, 0.0, 0.0])  # closure gap |(1,0)-(0,2)| = sqrt 5
    closure = gestalt_terms(za, zc)[3]
    torch.testing.assert_close(closure, torch.tensor(float(np.exp(-np.sqrt(5) / 2))))


def test_learnable_alpha_starts_at_paper_values_and_g_in_unit_interval(tiny_model_config):
    model = GPCModel(config=tiny_model_config)
    torch.testing.assert_close(
        model.gestalt.alpha.detach(), torch.tensor([0.3, 0.7, 0.3, 0.4, 0.2])
    )
    z = torch.randn(3, 12, 32)
    g = model.similarity(z, torch.randn(3, 12, 32))
    assert bool(((g >= 0) & (g <= 1)).all())
    torch.testing.assert_close(model.similarity(z, z), torch.ones(3))


def test_gumbel_hard_sample_is_one_hot_deterministic_and_passes_gradients():
    logits = torch.randn(5, 40, generator=torch.Generator().manual_seed(0), requires_grad=True)
    y1 = gumbel_softmax(logits, tau=0.5, hard=True, generator=torch.Generator().manual_seed(3))
    y2 = gumbel_softmax(logits, tau=0.5, hard=True, generator=torch.Generator().manual_seed(3))
    assert torch.equal(y1, y2)
    assert set(y1.detach().unique().tolist()) <= {0.0, 1.0}
    torch.testing.assert_close(y1.sum(-1), torch.ones(5))
    (y1 * torch.arange(40.0)).sum().backward()  # straight-through: soft sample's gradient
    assert logits.grad is not None and float(logits.grad.abs().sum()) > 0


def test_descriptor_invariant_to_sector_rotation(tiny_model_config, room, lidar2d_params):
    model = GPCModel(config=tiny_model_config).eval()
    polar = _polar(room, [0.0, 0.5, 0.0], lidar2d_params, 360)
    grids = np.stack([polar, scans.rotate_polar_bins(polar, 3 * 30)])
    with torch.no_grad():
        d = model.descriptor(model.encode_lidar(torch.from_numpy(grids)))
    torch.testing.assert_close(d[0], d[1], atol=1e-5, rtol=0)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(2))


def test_lidar3d_and_radio_shapes(tiny_model_config, room, lidar3d_params):
    from synthetic_scans import lidar3d_scan

    model = GPCModel(config=tiny_model_config).eval()
    obs = observe(lidar3d_scan(room, np.zeros(3), lidar3d_params), lidar3d_params, bins=360)
    assert obs.polar.shape == (16, 360)
    z = model.encode_lidar(torch.from_numpy(obs.polar[None]), "lidar3d")
    assert z.shape == (1, 12, 32)
    rssi = torch.tensor([[-60.0, -70.0, -100.0, -55.0]])
    zr = model.encode_radio(rssi, torch.tensor([[0.0, 0], [10, 0], [0, 10], [10, 10]]))
    assert zr.shape == (1, 12, 32)
    # radio has no bearing: all sectors equal, so its latents ignore rotation
    torch.testing.assert_close(zr, roll_latents(zr, 5))


def test_config_rejects_sectors_that_do_not_divide_bins():
    with pytest.raises(ValueError, match="multiple of num_latents"):
        ModelConfig(num_latents=32, polar_bins=360)


@pytest.mark.parametrize("m", [12, 13])
def test_ring_terms_equal_the_terms_of_every_rolled_array(m):
    """ring_gestalt_terms(za, zb)[u, k] == gestalt_terms(za, roll_k(zb[u])) for all u, k."""
    from frontend_model.model import ring_gestalt_terms

    g = torch.Generator().manual_seed(m)
    za, zb = torch.randn(m, 8, generator=g), torch.randn(3, m, 8, generator=g)
    ring = ring_gestalt_terms(za, zb)  # (3, M, 5)
    ref = torch.stack(
        [torch.stack([gestalt_terms(za, roll_latents(z, k)) for k in range(m)]) for z in zb]
    )
    torch.testing.assert_close(ring, ref, atol=1e-5, rtol=0)


def test_default_ring_makes_every_yaw_bin_a_roll(room, lidar2d_params):
    """M = A (the default): rotating the scan by any whole bin rolls the latents exactly."""
    cfg = ModelConfig()
    assert cfg.bins_per_sector == 1
    torch.manual_seed(0)
    model = GPCModel(config=cfg).eval()
    polar = _polar(room, [0.1, 0.2, 0.3], lidar2d_params, cfg.polar_bins)
    grids = np.stack([scans.rotate_polar_bins(polar, k) for k in (0, 1, 37)])
    with torch.no_grad():
        z = model.encode_lidar(torch.from_numpy(grids))
    for i, k in enumerate((1, 37), start=1):
        assert torch.allclose(roll_latents(z[0], k), z[i], atol=EQUIVARIANCE_TOL)


def test_radio_one_row_shortcut_equals_the_full_ring(tiny_model_config):
    """Radio bytes carry no angle: computing one latent row and repeating it is exact."""
    torch.manual_seed(0)
    model = GPCModel(config=tiny_model_config).eval()
    rssi, xy = torch.rand(3, 5) * -60 - 40, torch.rand(5, 2) * 30
    enc, m = model.encoder, tiny_model_config.num_latents
    c = model.bytes.radio(rssi, xy)
    x = enc.latent0.expand(3, m, -1)
    with torch.no_grad():
        for _ in range(tiny_model_config.num_iterations):
            x = x + enc.cross(x, c, None)
            x = x + enc.self_attn(x)
            x = x + enc.ffn(enc.ffn_ln(x))
        torch.testing.assert_close(model.encode_radio(rssi, xy), enc.ln_f(x), atol=1e-5, rtol=0)
