"""The GPC model: ring Perceiver encoder (eq. 5-7), gestalt similarity (eq. 8-13) and the
candidate scoring of the Gumbel-softmax calibrator (eq. 14), in one file.

The one idea that makes eq. (14) exact and cheap: the M latent queries are tied to a ring of
azimuth sectors. Latent m looks at the scan from azimuth `-pi + m * 2 pi / M`: its byte array
carries each byte's angle *relative to the sector*, the initial latent row is the same for every
m, and the latent self-attention only knows the ring offset between two queries. The encoder is
then equivariant to the cyclic group of the ring: rotating a scan by `k * 2 pi / M` (k whole
sectors, `k * A / M` polar bins) rolls the latent array by k rows, exactly up to float rounding.
Eq. (11)-(13) already read the latents as an ordered ring (neighbours, ends, mirror pairs), so
this gives them their geometric meaning. Rotations within a sector and translations are applied
to the scan (exact re-projection, `scans.transform_polar`) and re-encoded; see `calibrator.py`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from frontend_model.config import ModelConfig

SENSOR_KINDS = ("lidar2d", "lidar3d", "radio")
GESTALT_TERMS = ("proximity", "similarity", "continuity", "closure", "symmetry")


def fourier_features(x: torch.Tensor, bands: int) -> torch.Tensor:
    """(...,) angles in radians -> (..., 2 * bands): cos and sin of integer multiples (periodic)."""
    freqs = torch.arange(1, bands + 1, dtype=x.dtype, device=x.device)
    phase = x[..., None] * freqs  # (..., bands)
    return torch.cat([phase.cos(), phase.sin()], dim=-1)


def roll_latents(z: torch.Tensor, sectors: int | torch.Tensor) -> torch.Tensor:
    """Rotate latents by whole sectors, (..., M, E): row m of the result is row m - k of z."""
    if isinstance(sectors, int):
        return torch.roll(z, sectors, dims=-2)
    m = z.shape[-2]
    idx = (torch.arange(m, device=z.device) - sectors[..., None]) % m  # (..., M)
    return torch.gather(z, -2, idx[..., None].expand(*idx.shape, z.shape[-1]))


# --- byte arrays ---------------------------------------------------------------------------------


class ByteEmbedding(nn.Module):
    """Step 1 of sect. 4.1: a scan -> byte array B (L x D), one projection per sensor kind.

    - lidar2d / lidar3d: one byte per polar bin (L = A); its content is, per row, a validity flag
      and log(1 + r) / log(1 + range_scale_m). Its angle is not in the content: it enters as the
      angle relative to each latent's sector (`RingPerceiver`), which is what makes rotations
      shifts.
    - radio: one byte per beacon (L = K): validity, normalised RSSI, and Fourier features of the
      beacon position (a beacon embedding that carries over to unseen beacon layouts). Radio has no
      bearing, so its bytes have no angle and all M latents come out equal: radio latents are
      invariant to rotation, and the calibrator gives radio pairs translation only.

    A learned sensor-type embedding is added so one shared encoder serves all three kinds.
    """

    def __init__(self, *, config: ModelConfig) -> None:
        super().__init__()
        d, rows, bands = config.latent_dim, config.lidar3d_rows, config.fourier_bands
        self.config = config
        self.proj = nn.ModuleDict(
            {
                "lidar2d": nn.Linear(2, d),
                "lidar3d": nn.Linear(2 * rows, d),
                "radio": nn.Linear(2 + 4 * bands, d),
            }
        )
        self.sensor = nn.Embedding(len(SENSOR_KINDS), d)

    def lidar(self, polar: torch.Tensor, kind: str) -> torch.Tensor:
        """(B, rows, A) ranges in metres -> (B, A, D)."""
        valid = (polar > 0).to(polar.dtype)
        r = torch.log1p(polar.clamp(min=0)) / math.log1p(self.config.range_scale_m)
        feats = torch.cat([valid, r * valid], dim=1).transpose(1, 2)  # (B, A, 2 * rows)
        return self.proj[kind](feats) + self.sensor.weight[SENSOR_KINDS.index(kind)]

    def radio(self, rssi_dbm: torch.Tensor, beacon_xy_m: torch.Tensor) -> torch.Tensor:
        """(B, K) RSSI and (K, 2) beacon positions -> (B, K, D)."""
        cfg = self.config
        valid = (rssi_dbm > cfg.rssi_floor_dbm).to(rssi_dbm.dtype)
        level = (rssi_dbm - cfg.rssi_floor_dbm) / (cfg.rssi_ref_dbm - cfg.rssi_floor_dbm)
        where = fourier_features(beacon_xy_m / cfg.beacon_scale_m * math.pi, cfg.fourier_bands)
        where = where.reshape(1, -1, 4 * cfg.fourier_bands).expand(rssi_dbm.shape[0], -1, -1)
        feats = torch.cat([valid[..., None], (level * valid)[..., None], where], dim=-1)
        return self.proj["radio"](feats) + self.sensor.weight[SENSOR_KINDS.index("radio")]


# --- the ring Perceiver, eq. (5)-(7) -----------------------------------------------------------


class RingCrossAttention(nn.Module):
    """Eq. (5), Y = softmax(X B^T / sqrt(D)) B, with latent m seeing B in its own sector's frame.

    The byte array seen by latent m is `B^(m)_l = c_l + P(phi_l - theta_m)`: content c_l plus an
    embedding of the byte's angle relative to the sector. Keys and values are linear, so they
    split into a content part (per batch) and a relative part (M, L, D) that is the same for every
    scan of a sensor: the cost stays O(M L D) and no (B, M, L, D) tensor is built.
    """

    def __init__(self, *, dim: int) -> None:
        super().__init__()
        self.ln_q, self.ln_kv = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.k_rel, self.v_rel = nn.Linear(dim, dim, bias=False), nn.Linear(dim, dim, bias=False)
        self.out = nn.Linear(dim, dim)
        self.scale = dim**-0.5

    def forward(self, x: torch.Tensor, c: torch.Tensor, rel: torch.Tensor | None) -> torch.Tensor:
        q = self.q(self.ln_q(x))  # (B, M, D)
        c = self.ln_kv(c)
        logits = torch.einsum("bmd,bld->bml", q, self.k(c))  # (B, M, L)
        if rel is not None:
            logits = logits + torch.einsum("bmd,mld->bml", q, self.k_rel(rel))
        attn = torch.softmax(logits * self.scale, dim=-1)  # (B, M, L)
        y = attn @ self.v(c)  # (B, M, D)
        if rel is not None:
            y = y + torch.einsum("bml,mld->bmd", attn, self.v_rel(rel))
        return self.out(y)


class RingSelfAttention(nn.Module):
    """The softmax(Y Y^T / sqrt(E)) Y of eq. (6), multi-head, with a learned bias per ring offset
    `(m' - m) mod M` instead of absolute positions: a circulant bias keeps the ring equivariance."""

    def __init__(self, *, dim: int, heads: int, num_latents: int) -> None:
        super().__init__()
        self.ln = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.heads = heads
        self.offset_bias = nn.Parameter(torch.zeros(heads, num_latents))
        m = torch.arange(num_latents)
        self.offset: torch.Tensor
        self.register_buffer("offset", (m[None, :] - m[:, None]) % num_latents, persistent=False)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        b, m, e = y.shape
        qkv = self.qkv(self.ln(y)).reshape(b, m, 3, self.heads, e // self.heads)  # (B,M,3,H,E/H)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, H, M, E/H)
        # one query (radio's collapsed ring, `RingPerceiver.forward`): softmax over one key is 1
        bias = self.offset_bias[:, self.offset] if m > 1 else None  # (H, M, M)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # (B, H, M, E/H)
        return self.out(out.transpose(1, 2).reshape(b, m, e))  # (B, M, E)


class RingPerceiver(nn.Module):
    """Eq. (5)-(7): T repeats of cross-attention then a latent transformer layer.

    Choices where the paper is loose:
    - X^0 (Step 1, "a random latent array") is one learned row repeated M times: any per-query
      embedding would break the ring equivariance; the queries differ through their sectors.
    - Eq. (5) and (6) are used in the standard pre-LayerNorm residual form of the Perceiver
      (Y = X + CA(X, B); Z = Y + SA(Y); Z = Z + FFN(LN Z)), which holds eq. (6)'s terms but keeps
      the attention output on the residual path; eq. (6) as printed feeds it only into the FFN.
    - The weights are shared across the T repeats ("repeat Steps 2 and 3"), across agents, time
      steps and sensor kinds (Step 5).
    """

    def __init__(self, *, config: ModelConfig) -> None:
        super().__init__()
        e, m = config.latent_dim, config.num_latents
        self.config = config
        self.latent0 = nn.Parameter(torch.randn(e) * 0.02)
        self.rel_proj = nn.Linear(2 * config.fourier_bands, e)
        self.cross = RingCrossAttention(dim=e)
        self.self_attn = RingSelfAttention(dim=e, heads=config.num_heads, num_latents=m)
        self.ffn_ln = nn.LayerNorm(e)
        self.ffn = nn.Sequential(
            nn.Linear(e, config.ffn_mult * e), nn.GELU(), nn.Linear(config.ffn_mult * e, e)
        )
        self.ln_f = nn.LayerNorm(e)
        # Relative angle of polar bin l to sector m, from integers so that rolling the bytes by
        # one sector gives bit-identical table entries.
        a, s = config.polar_bins, config.bins_per_sector
        offset = (torch.arange(a)[None, :] - s * torch.arange(m)[:, None]) % a  # (M, A)
        self.rel_angle: torch.Tensor
        self.register_buffer("rel_angle", offset * (2 * math.pi / a), persistent=False)

    def forward(self, c: torch.Tensor, *, angular: bool) -> torch.Tensor:
        """(B, L, D) bytes -> (B, M, E) latents; `angular` bytes are the A polar bins."""
        rel = None
        m = self.config.num_latents
        if angular:
            rel = self.rel_proj(fourier_features(self.rel_angle, self.config.fourier_bands))
        else:
            # without angles all M queries see the same bytes and stay equal, and self-attention
            # over equal rows returns each row's own value: one row is computed, then repeated
            m = 1
        x = self.latent0.expand(c.shape[0], m, -1)  # (B, M, E)
        for _ in range(self.config.num_iterations):
            x = x + self.cross(x, c, rel)
            x = x + self.self_attn(x)
            x = x + self.ffn(self.ffn_ln(x))
        return self.ln_f(x).expand(-1, self.config.num_latents, -1)  # (B, M, E)


class RingCNN(nn.Module):
    """NoPerceiver ablation: a small circular CNN over the polar bins, pooled to the M sectors.

    Circular padding, stride 1 and one pooling step of exactly A / M bins keep the same ring
    equivariance as the Perceiver, so the calibrator works unchanged. Radio bytes have no order,
    so they are mean-pooled through an MLP and the row is repeated over the ring.
    """

    def __init__(self, *, config: ModelConfig) -> None:
        super().__init__()
        e = config.latent_dim
        self.config = config
        convs: list[nn.Module] = []
        for dilation in (1, 2, 4):
            convs += [
                nn.Conv1d(
                    e, e, 5, padding=2 * dilation, dilation=dilation, padding_mode="circular"
                ),
                nn.GELU(),
            ]
        self.convs = nn.Sequential(*convs)
        self.ring = nn.Conv1d(e, e, 3, padding=1, padding_mode="circular")
        self.mlp = nn.Sequential(nn.Linear(e, e), nn.GELU(), nn.Linear(e, e))
        self.ln_f = nn.LayerNorm(e)

    def forward(self, c: torch.Tensor, *, angular: bool) -> torch.Tensor:
        if not angular:
            row = self.mlp(c).mean(dim=1, keepdim=True)  # (B, 1, E)
            return self.ln_f(row.expand(-1, self.config.num_latents, -1))
        h = self.convs(c.transpose(1, 2))  # (B, E, A)
        h = F.avg_pool1d(h, self.config.bins_per_sector)  # (B, E, M)
        h = h + self.ring(F.gelu(h))
        return self.ln_f(h.transpose(1, 2))  # (B, M, E)


# --- gestalt similarity, eq. (8)-(13) ----------------------------------------------------------


def _norm(x: torch.Tensor) -> torch.Tensor:
    """Euclidean norm with a finite gradient at 0 (g(Z, Z) is the training target)."""
    return torch.sqrt((x * x).sum(-1) + 1e-12)


def gestalt_terms(za: torch.Tensor, zb: torch.Tensor) -> torch.Tensor:
    """(..., M, E) x (..., M, E) -> (..., 5): eq. (9)-(13), each mapped to [0, 1], 1 when za = zb.

    Distances are divided by sqrt(E) (an RMS per element) so that exp(-d) does not vanish for
    LayerNormed latents of norm sqrt(E). Queries are a ring (model.py docstring), so eq. (11)
    includes the wrap-around pair M -> 1.
    - eq. (9) proximity: exp(-mean_m |za_m - zb_m|).
    - eq. (10) similarity: printed as 1 - mean cosine, a *distance*; we use the similarity
      reading (1 + mean cosine) / 2, so that g grows with agreement as eq. (14) maximises it.
    - eq. (11) continuity: exp(-mean_m ||za_{m+1} - za_m| - |zb_{m+1} - zb_m||).
    - eq. (12) closure, as printed exp(-|Z_i^1 - Z_i^M| - |Z_j^1 - Z_j^M|), does not compare the
      two arrays (it is largest for two "closed" arrays, whatever they are). We compare the two
      closure gaps instead: exp(-||za_1 - za_M| - |zb_1 - zb_M||).
    - eq. (13) symmetry, as printed, adds the mirror symmetry of each array and can reach 2; we
      compare the two degrees of symmetry: 1 - |sym(za) - sym(zb)| / 2 with
      sym(z) = (2 / M) sum_{m <= M/2} cos(z_m, z_{M-m+1}) in [-1, 1].
    """
    scale = za.shape[-1] ** 0.5
    prox = torch.exp(-_norm(za - zb).mean(-1) / scale)
    cos = F.cosine_similarity(za, zb, dim=-1, eps=1e-8)  # (..., M)
    sim = (1 + cos.mean(-1)) / 2

    def steps(z: torch.Tensor) -> torch.Tensor:
        return _norm(torch.roll(z, -1, dims=-2) - z) / scale  # (..., M), ring neighbours

    cont = torch.exp(-(steps(za) - steps(zb)).abs().mean(-1))

    def gap(z: torch.Tensor) -> torch.Tensor:
        return _norm(z[..., 0, :] - z[..., -1, :]) / scale

    clos = torch.exp(-(gap(za) - gap(zb)).abs())

    def symmetry(z: torch.Tensor) -> torch.Tensor:
        half = z.shape[-2] // 2
        mirror = torch.flip(z, dims=[-2])[..., :half, :]
        return F.cosine_similarity(z[..., :half, :], mirror, dim=-1, eps=1e-8).mean(-1)

    sym = 1 - (symmetry(za) - symmetry(zb)).abs() / 2
    return torch.stack([prox, sim, cont, clos, sym], dim=-1)


def _roll_index(m: int, device: torch.device) -> torch.Tensor:
    """(M, M) index: entry [k, m] = (m - k) mod M, row m of `roll_latents(z, k)` (a gather)."""
    r = torch.arange(m, device=device)
    return (r[None, :] - r[:, None]) % m


def ring_gestalt_terms(za: torch.Tensor, zb: torch.Tensor) -> torch.Tensor:
    """Eq. (9)-(13) for every whole-sector rotation of zb at once:
    (..., M, E) x (..., U, M, E) -> (..., U, M, 5), entry [u, k] = gestalt_terms(za,
    roll_latents(zb[u], k)).

    This is what makes the M-fold yaw search cheap: instead of materialising M rolled copies, each
    term is read off an M x M table of one pair of arrays (pairwise distances and cosines for
    eq. 9-10, ring steps for eq. 11-12, self-cosines for eq. 13) along its k-th wrapped diagonal.
    """
    m, scale = za.shape[-2], za.shape[-1] ** 0.5
    za = za.unsqueeze(-3)  # (..., 1, M, E)
    idx = _roll_index(m, za.device)  # (M_k, M_m)
    rows = torch.arange(m, device=za.device)

    def diagonals(table: torch.Tensor) -> torch.Tensor:
        """(..., U, M_m, M_j) -> (..., U, M_k, M_m): entry [k, m] = table[m, (m - k) % M]."""
        return table[..., rows[None, :], idx]

    # |a - b|^2 = |a|^2 + |b|^2 - 2 a.b: an (M, M) table per pair without a (U, M, M, E) tensor
    sq = (za * za).sum(-1)[..., :, None] + (zb * zb).sum(-1)[..., None, :] - 2 * za @ zb.mT
    dist = torch.sqrt(sq.clamp(min=0) + 1e-12)  # (..., U, M_m, M_j)
    prox = torch.exp(-diagonals(dist).mean(-1) / scale)  # (..., U, M_k)
    na, nb = F.normalize(za, dim=-1, eps=1e-8), F.normalize(zb, dim=-1, eps=1e-8)
    sim = (1 + diagonals(na @ nb.mT).mean(-1)) / 2

    steps_a = _norm(torch.roll(za, -1, dims=-2) - za) / scale  # (..., 1, M)
    steps_b = _norm(torch.roll(zb, -1, dims=-2) - zb) / scale  # (..., U, M)
    steps_b_rolled = steps_b[..., idx]  # (..., U, M_k, M_m): steps of roll_k(zb) = steps_b[m-k]
    cont = torch.exp(-(steps_a.unsqueeze(-2) - steps_b_rolled).abs().mean(-1))
    gap_a = _norm(za[..., 0, :] - za[..., -1, :]) / scale  # (..., 1)
    gap_b = steps_b[..., (m - 1 - rows) % m]  # (..., U, M_k): |zb_{-k} - zb_{M-1-k}|
    clos = torch.exp(-(gap_a[..., None] - gap_b).abs())

    half = m // 2
    sym_a = F.cosine_similarity(
        za[..., :half, :], torch.flip(za, dims=[-2])[..., :half, :], dim=-1, eps=1e-8
    ).mean(-1)  # (..., 1)
    self_cos = nb @ nb.mT  # (..., U, M, M)
    i = (rows[None, :half] - rows[:, None]) % m  # (M_k, half): m - k
    j = (m - 1 - rows[None, :half] - rows[:, None]) % m  # (M_k, half): M - 1 - m - k
    sym_b = self_cos[..., i, j].mean(-1)  # (..., U, M_k)
    sym = 1 - (sym_a[..., None] - sym_b).abs() / 2
    return torch.stack([prox, sim, cont, clos, sym], dim=-1)


class GestaltSimilarity(nn.Module):
    """Eq. (8), g = sum_k alpha_k g_k, with learnable alpha > 0 (a softplus of a free parameter),
    initialised to the paper's best (0.3, 0.7, 0.3, 0.4, 0.2) and divided by sum(alpha) so that
    g stays in [0, 1] as the paper's signature g: R^{MxE} x R^{MxE} -> [0, 1] demands."""

    def __init__(self, *, alpha_init: tuple[float, ...]) -> None:
        super().__init__()
        alpha = torch.tensor(alpha_init, dtype=torch.float32)
        self.alpha_raw = nn.Parameter(alpha + torch.log(-torch.expm1(-alpha)))  # softplus^-1

    @property
    def alpha(self) -> torch.Tensor:
        return F.softplus(self.alpha_raw)

    def forward(self, za: torch.Tensor, zb: torch.Tensor) -> torch.Tensor:
        alpha = self.alpha
        return (gestalt_terms(za, zb) * alpha).sum(-1) / alpha.sum()

    def ring(self, za: torch.Tensor, zb: torch.Tensor) -> torch.Tensor:
        """Eq. (8) for all M rotations of each zb: (..., M, E), (..., U, M, E) -> (..., U, M)."""
        alpha = self.alpha
        return (ring_gestalt_terms(za, zb) * alpha).sum(-1) / alpha.sum()


# --- Gumbel-softmax, eq. (14) --------------------------------------------------------------------


def gumbel_softmax(
    logits: torch.Tensor, *, tau: float, hard: bool, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Relaxed sample over the last axis; `hard` gives a one-hot with the soft sample's gradient
    (straight-through). A seeded `generator` makes the draw deterministic."""
    u = torch.rand(logits.shape, generator=generator, dtype=logits.dtype).clamp(1e-10, 1 - 1e-7)
    soft = torch.softmax((logits - torch.log(-torch.log(u))) / tau, dim=-1)
    if not hard:
        return soft
    one_hot = F.one_hot(soft.argmax(-1), logits.shape[-1]).to(soft.dtype)
    return one_hot - soft.detach() + soft


# --- the whole model --------------------------------------------------------------------------


class GPCModel(nn.Module):
    """Encoder + gestalt similarity + candidate logits + place-recognition descriptor."""

    def __init__(self, *, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.bytes = ByteEmbedding(config=config)
        cnn = config.variant == "no_perceiver"
        self.encoder: nn.Module = RingCNN(config=config) if cnn else RingPerceiver(config=config)
        self.gestalt = GestaltSimilarity(alpha_init=config.alpha_init)
        self.log_score_scale = nn.Parameter(torch.tensor(math.log(config.score_scale_init)))
        e = config.latent_dim
        self.descriptor_head = nn.Sequential(
            nn.Linear(2 * e, e), nn.GELU(), nn.Linear(e, config.descriptor_dim)
        )

    def encode_lidar(self, polar: torch.Tensor, kind: str = "lidar2d") -> torch.Tensor:
        """(B, rows, A) polar grids -> (B, M, E) latents Z*."""
        if polar.shape[-1] != self.config.polar_bins:
            raise ValueError(f"polar grid has {polar.shape[-1]} bins, config says polar_bins")
        return self.encoder(self.bytes.lidar(polar, kind), angular=True)

    def encode_radio(self, rssi_dbm: torch.Tensor, beacon_xy_m: torch.Tensor) -> torch.Tensor:
        """(B, K) RSSI, (K, 2) beacons -> (B, M, E); all M rows equal (no bearing)."""
        return self.encoder(self.bytes.radio(rssi_dbm, beacon_xy_m), angular=False)

    def similarity(self, za: torch.Tensor, zb: torch.Tensor) -> torch.Tensor:
        """Eq. (8): g(za, zb) in [0, 1], broadcast over leading axes."""
        return self.gestalt(za, zb)

    def candidate_logits(self, za: torch.Tensor, zc: torch.Tensor) -> torch.Tensor:
        """(B, M, E) and (B, C, M, E) candidates Z_b o x_c -> (B, C) logits s * g (eq. 14)."""
        return self.log_score_scale.exp() * self.similarity(za[:, None], zc)

    def ring_logits(self, za: torch.Tensor, zmoved: torch.Tensor) -> torch.Tensor:
        """(..., M, E) and (..., U, M, E) moved-scan latents -> (..., U, M) logits s * g of the
        U x M hypotheses "moved scan u, rotated by k whole sectors" (eq. 14)."""
        return self.log_score_scale.exp() * self.gestalt.ring(za, zmoved)

    def descriptor(self, z: torch.Tensor) -> torch.Tensor:
        """(B, M, E) -> (B, descriptor_dim), unit norm; mean and max over the ring make it
        exactly invariant to rotations by whole sectors (place recognition, sect. 4.2)."""
        pooled = torch.cat([z.mean(-2), z.amax(-2)], dim=-1)  # (B, 2E)
        return F.normalize(self.descriptor_head(pooled), dim=-1)
