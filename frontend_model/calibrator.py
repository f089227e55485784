"""The gestalt calibrator, eq. (14): x_ab = argmax_x g(Z_a, Z_b o x), searched coarse to fine.

The operator `Z_b o x`, undefined in the paper, is made exact: a hypothesis x = (u, yaw) with
yaw = n + k * A / M polar bins (0 <= n < A / M) means "move scan b by u in its own frame, then
rotate it by yaw". Then

    Z_b o x = roll_k( encode( roll_n( transform(scan_b, u) ) ) )

which is exactly `encode(transform(scan_b, x))` (the ring encoder turns k whole sectors into a
cyclic shift of the latents, `model.py`). One encoding per (u, n) serves all M sector rotations,
so the M-fold yaw search is free. The resulting relative pose is T_a_b = (R(yaw) u, yaw).

Search: level 0 is a translation grid of step `search_step_m` over +-`search_radius_m` times the
M sector rotations; each finer level halves the step, cuts the yaw step by three, and looks at
the 3 x 3 x 3 neighbours of the best `search_top_k` hypotheses. Variants (config.variant):
- gpc: hypotheses kept by the Gumbel-top-k trick, the answer a straight-through hard Gumbel-
  softmax sample at the end temperature, deterministic for the calibrator's seed;
- no_gumbel: greedy, top-1 at every level and argmax at the end;
- no_gestalt: a random hypothesis of the coarse grid ("random matching"), no refinement.

Covariance: the spread of the candidate distribution softmax(s * g) around the answer, plus a
floor of the final grid resolution. Confidence: g(Z_a, Z_b o x_hat) in [0, 1].
ICP refinement lives elsewhere: pass `refine` to `Calibrator.calibrate`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from api.errors import InputError
from api.schemas import Lidar2DParams, Lidar3DParams, RadioParams
from frontend_model import scans
from frontend_model.model import GPCModel, gumbel_softmax, roll_latents
from frontend_model.types import RelativePose

SensorParams = Lidar2DParams | Lidar3DParams | RadioParams
# (points_a (P, 3), points_b (Q, 3), T_init (3,)) -> (T_a_b (3,), cov_xyt (3, 3)) or None (fail)
RefineFn = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray] | None]


def wrap_angle(theta: np.ndarray | float) -> np.ndarray:
    return (np.asarray(theta) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Observation:
    """A scan prepared for the model: a polar grid (lidar) or RSSI with beacons (radio).

    `points` (P, 3) are the sensor-frame points the operator moves: the raw beams in 2D, the
    returns of a 360-bin grid in 3D (a cap on the cost of moving a 16 x 1024 range image).
    """

    kind: str
    polar: np.ndarray | None = None  # (rows, A)
    elevations_rad: np.ndarray | None = None  # (rows,)
    points: np.ndarray | None = None  # (P, 3)
    rssi_dbm: np.ndarray | None = None  # (K,)
    beacon_xy_m: np.ndarray | None = None  # (K, 2)
    radio: RadioParams | None = None

    @property
    def grid(self) -> np.ndarray:
        """The polar grid of a lidar observation, (rows, A)."""
        if self.polar is None:
            raise InputError(f"a {self.kind} observation has no polar grid")
        return self.polar

    @property
    def rssi(self) -> np.ndarray:
        """RSSI of a radio observation, (K,)."""
        if self.rssi_dbm is None or self.beacon_xy_m is None:
            raise InputError(f"a {self.kind} observation has no RSSI")
        return self.rssi_dbm


LIDAR3D_POINT_BINS = 360


def observe(scan: np.ndarray, sensor: SensorParams, *, bins: int) -> Observation:
    """A wire scan (ranges or RSSI, api.schemas.Scan.values()) -> Observation."""
    if isinstance(sensor, Lidar2DParams):
        return Observation(
            "lidar2d",
            polar=scans.polar_from_lidar2d(scan, sensor, bins),
            elevations_rad=np.zeros(1),
            points=scans.lidar2d_points(scan, sensor),
        )
    if isinstance(sensor, Lidar3DParams):
        elev = scans.lidar3d_elevations_rad(sensor)
        fine = scans.polar_from_lidar3d(scan, sensor, LIDAR3D_POINT_BINS)
        return Observation(
            "lidar3d",
            polar=scans.polar_from_lidar3d(scan, sensor, bins),
            elevations_rad=elev,
            points=scans.points_from_polar(fine, elev),
        )
    if isinstance(sensor, RadioParams):
        rssi, xy = scans.radio_features(scan, sensor)
        return Observation("radio", rssi_dbm=rssi, beacon_xy_m=xy, radio=sensor)
    raise InputError(f"unknown sensor {type(sensor).__name__}")


def observe_planar(scan: np.ndarray, sensor: Lidar3DParams, *, bins: int) -> Observation:
    """A 3D range image seen as a planar scan: the returns of the rows within
    `PLANAR_ELEVATION_RAD` of the horizontal, projected onto the plane (range r cos(elevation)),
    binned like a lidar2d scan. Walls are vertical, so this slice looks like what a 2D laser at
    the mount height sees, and the lidar2d encoder (trained on far more pairs than lidar3d) reads
    it; `Calibrator(lidar3d_planar=True)` calibrates lidar3d pairs this way."""
    image = np.asarray(scan, dtype=np.float64).reshape(sensor.rows, sensor.cols)
    elev = scans.lidar3d_elevations_rad(sensor)
    rows = np.flatnonzero(np.abs(elev) <= PLANAR_ELEVATION_RAD)
    azim = -np.pi + 2.0 * np.pi * np.arange(sensor.cols) / sensor.cols
    ok = (image[rows] >= sensor.range_min_m) & (image[rows] <= sensor.range_max_m)
    r_idx, c_idx = np.nonzero(ok)
    rho = image[rows][r_idx, c_idx] * np.cos(elev[rows][r_idx])
    points = np.stack([rho * np.cos(azim[c_idx]), rho * np.sin(azim[c_idx]), np.zeros_like(rho)], 1)
    zero = np.zeros(1)
    return Observation(
        "lidar2d",
        polar=scans.transform_points(points, np.zeros(3), zero, bins)[0],  # (1, A)
        elevations_rad=zero,
        points=points,
    )


PLANAR_ELEVATION_RAD = math.radians(2.5)


def hypothesis_poses(hyps: np.ndarray, bins: int) -> np.ndarray:
    """(C, 3) hypotheses (u_x, u_y, yaw_bins) -> (C, 3) T_a_b = (R(yaw) u, yaw)."""
    yaw = wrap_angle(hyps[:, 2] * (2 * np.pi / bins))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * hyps[:, 0] - s * hyps[:, 1], s * hyps[:, 0] + c * hyps[:, 1], yaw], 1)


def move_grids(obs: Observation, moves: np.ndarray, *, bins: int) -> np.ndarray:
    """The scan side of `Z_b o x`: moves (u_x, u_y, n), (U, 3) -> (U, rows, A) grids of scan b
    moved by u in its own frame, then rotated by n < A / M polar bins."""
    assert obs.points is not None and obs.elevations_rad is not None
    shift = np.zeros((len(moves), 3))
    shift[:, :2] = moves[:, :2]
    moved = scans.transform_points(obs.points, shift, obs.elevations_rad, bins)  # (U, rows, A)
    n = np.rint(moves[:, 2]).astype(np.int64)
    if np.any(n):
        moved = np.stack(
            [scans.rotate_polar_bins(g, int(k)) for g, k in zip(moved, n, strict=True)]
        )
    return moved


def encode_moves(model: GPCModel, obs: Observation, moves: np.ndarray) -> torch.Tensor:
    """Latents of scan b under each move (u_x, u_y, n), (U, 3) -> (U, M, E); differentiable.
    Rolling a row of the result by k sectors gives the hypothesis yaw = n + k A / M bins."""
    grids = move_grids(obs, moves, bins=model.config.polar_bins)
    return model.encode_lidar(torch.from_numpy(grids), obs.kind)


def split_yaw(hyps: np.ndarray, per_sector: int) -> tuple[np.ndarray, np.ndarray]:
    """(C, 3) hypotheses (u_x, u_y, yaw_bins) -> ((C, 3) moves (u_x, u_y, n), (C,) sectors k)."""
    yaw = np.rint(hyps[:, 2]).astype(np.int64)
    n, k = yaw % per_sector, yaw // per_sector
    return np.stack([hyps[:, 0], hyps[:, 1], n], axis=1), k


def encode_hypotheses(model: GPCModel, obs: Observation, hyps: np.ndarray) -> torch.Tensor:
    """Z_b o x for each hypothesis (u_x, u_y, yaw_bins), (C, 3) -> (C, M, E); differentiable.

    One encoding per distinct (u, yaw mod A/M); the whole sectors are a roll of the latents.
    """
    cfg = model.config
    moves, k = split_yaw(hyps, cfg.bins_per_sector)
    uniq, inverse = np.unique(moves, axis=0, return_inverse=True)
    z = encode_moves(model, obs, uniq)  # (U, M, E)
    return roll_latents(z[torch.from_numpy(inverse.reshape(-1))], torch.from_numpy(k))


def _subgrid_offset(moves: np.ndarray, scores: np.ndarray, best: int, step: float) -> np.ndarray:
    """Sub-step translation of move `best`: a parabola along x and along y through its two
    neighbours at the finest grid step, where both were encoded (else 0 on that axis)."""
    index = {tuple(np.round(mv, 6)): i for i, mv in enumerate(moves)}
    offset = np.zeros(2)
    for axis in range(2):
        d = np.zeros(3)
        d[axis] = step
        lo = index.get(tuple(np.round(moves[best] - d, 6)))
        hi = index.get(tuple(np.round(moves[best] + d, 6)))
        if lo is not None and hi is not None:
            offset[axis] = step * subbin_offset(scores[lo], scores[best], scores[hi])
    return offset


def subbin_offset(left: float, centre: float, right: float) -> float:
    """Vertex of the parabola through three equally spaced scores, in bins, within +-0.5."""
    curvature = left - 2 * centre + right
    if curvature >= 0:
        return 0.0
    return float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5))


@dataclass(frozen=True)
class SearchResult:
    T_a_b: np.ndarray  # (3,)
    cov_xyt: np.ndarray  # (3, 3)
    confidence: float
    poses: np.ndarray  # (C, 3) every evaluated candidate
    logits: np.ndarray  # (C,)
    coarse_g: float = float("nan")  # the best g of the coarse level


class Calibrator:
    """Inference on scan pairs with a (trained) GPCModel: encode, describe, calibrate.

    Example:
        cal = Calibrator(model=load_model(path))
        rel = cal.calibrate(ranges_a, ranges_b, Lidar2DParams(), agent_a="a1", agent_b="a2")
        rel.T_a_b, rel.cov_xyt, rel.confidence
    """

    def __init__(self, *, model: GPCModel, seed: int = 0, lidar3d_planar: bool = False) -> None:
        self.lidar3d_planar = lidar3d_planar
        self.model = model.eval()
        self.config = model.config
        self.generator = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)

    def observe(self, scan: np.ndarray, sensor: SensorParams) -> Observation:
        """`observe`, or `observe_planar` for lidar3d when `lidar3d_planar`."""
        if self.lidar3d_planar and isinstance(sensor, Lidar3DParams):
            return observe_planar(scan, sensor, bins=self.config.polar_bins)
        return observe(scan, sensor, bins=self.config.polar_bins)

    # --- encoder and place recognition
    @torch.no_grad()
    def encode(self, obs: Observation) -> torch.Tensor:
        """Observation -> (M, E) latents Z*."""
        return self.encode_batch([obs])[0]

    @torch.no_grad()
    def encode_batch(self, observations: list[Observation]) -> torch.Tensor:
        """N observations of one kind -> (N, M, E), one batched forward pass."""
        if not observations:
            raise InputError("encode_batch needs at least one observation")
        first = observations[0]
        if first.kind == "radio":
            assert first.beacon_xy_m is not None
            rssi = torch.from_numpy(np.stack([o.rssi for o in observations]))
            return self.model.encode_radio(rssi, torch.from_numpy(first.beacon_xy_m))
        grids = torch.from_numpy(np.stack([o.grid for o in observations]))  # (N, rows, A)
        return self.model.encode_lidar(grids, first.kind)

    @torch.no_grad()
    def descriptors(self, observations: list[Observation]) -> np.ndarray:
        """(N, descriptor_dim) unit-norm place descriptors."""
        return self.model.descriptor(self.encode_batch(observations)).numpy()

    def candidate_pairs(self, observations: list[Observation]) -> list[tuple[int, int, float]]:
        """Place recognition: (i, j, cosine) for i < j whose descriptor cosine passes
        `place_threshold`, best first: the pairs that deserve a pose search."""
        d = self.descriptors(observations)
        cos = d @ d.T
        i, j = np.triu_indices(len(d), k=1)
        score = cos[i, j]
        order = [o for o in np.argsort(-score) if score[o] >= self.config.place_threshold]
        return [(int(i[o]), int(j[o]), float(score[o])) for o in order]

    # --- eq. (14)
    def _select(self, logits: torch.Tensor, count: int) -> np.ndarray:
        """Indices of the `count` hypotheses kept: Gumbel-top-k (gpc) or greedy top-1."""
        if self.config.variant == "no_gumbel":
            count = 1
            noisy = logits
        else:
            u = torch.rand(logits.shape, generator=self.generator).clamp(1e-10, 1 - 1e-7)
            noisy = logits / self.config.gumbel_tau_end - torch.log(-torch.log(u))
        return torch.topk(noisy, min(count, len(logits))).indices.numpy()

    @torch.no_grad()
    def search(
        self, za: torch.Tensor, obs_b: Observation, *, min_coarse_g: float | None = None
    ) -> SearchResult:
        """Eq. (14) on a lidar pair: (M, E) latents of a, observation of b -> SearchResult.

        Every encoded move (u, n) is scored against all M sector rotations at once
        (`GPCModel.ring_logits`), so the candidates are U x M for U encodings.
        `min_coarse_g`: stop after the coarse level when no coarse candidate reaches this g
        (the finer levels cost about three quarters of a search); the result then holds the
        best coarse candidate, with `coarse_g` equal to its confidence.
        """
        cfg = self.config
        per, bins, m = cfg.bins_per_sector, cfg.polar_bins, cfg.num_latents
        step = cfg.search_step_m
        axis = np.arange(-cfg.search_radius_m, cfg.search_radius_m + 1e-9, step)
        ux, uy = np.meshgrid(axis, axis, indexing="ij")
        moves = np.stack([ux.ravel(), uy.ravel(), np.zeros(ux.size)], axis=1)  # (U0, 3)
        seen: list[np.ndarray] = []
        all_logits: list[torch.Tensor] = []
        levels = 1 if cfg.variant == "no_gestalt" else cfg.search_levels
        yaw_step = per
        for level in range(levels):
            if level:
                step, yaw_step = step / 2, max(1, round(yaw_step / 3))
                moves = self._neighbours(seen, all_logits, step, yaw_step if per > 1 else 0)
                if not len(moves):
                    break
            zc = encode_moves(self.model, obs_b, moves)  # (U, M, E)
            all_logits.append(self.model.ring_logits(za, zc))  # (U, M)
            seen.append(moves)
            if level == 0:
                coarse_g = float(all_logits[0].max() / self.model.log_score_scale.exp())
                if min_coarse_g is not None and coarse_g < min_coarse_g:
                    break
        moves_all, logits = np.concatenate(seen), torch.cat(all_logits)  # (U, 3), (U, M)
        flat = logits.reshape(-1)
        if cfg.variant == "no_gestalt":
            pick = int(self.rng.integers(len(flat)))
        elif cfg.variant == "no_gumbel":
            pick = int(flat.argmax())
        else:
            # a hard sample of the candidate distribution at the end temperature of training,
            # softmax(s g / tau_end); the straight-through form is the one training used
            one_hot = gumbel_softmax(
                flat / cfg.gumbel_tau_end, tau=1.0, hard=True, generator=self.generator
            )
            pick = int(one_hot.argmax())
        u, k = divmod(pick, m)
        hyps = candidate_hypotheses(moves_all, per, m)  # (U * M, 3)
        best = hyps[pick].copy()
        if per == 1 and cfg.variant != "no_gestalt":  # neighbouring rolls are the next yaw bins
            row = logits[u].numpy()
            best[2] += subbin_offset(row[(k - 1) % m], row[k], row[(k + 1) % m])
            best[:2] += _subgrid_offset(moves_all, logits[:, k].numpy(), u, step)
        poses = hypothesis_poses(hyps, bins)
        T = hypothesis_poses(best[None], bins)[0]
        floor_xy = max(cfg.min_sigma_xy_m, step / math.sqrt(12))
        floor_rad = max(cfg.min_sigma_rad, yaw_step * 2 * math.pi / bins / math.sqrt(12))
        cov = spread_covariance(poses, flat.numpy(), T, floor_xy, floor_rad)
        confidence = float(flat[pick] / self.model.log_score_scale.exp())
        return SearchResult(T, cov, confidence, poses, flat.numpy(), coarse_g)

    def _neighbours(
        self, seen: list[np.ndarray], logits: list[torch.Tensor], step: float, yaw_step: int
    ) -> np.ndarray:
        """Moves (u, n) around the `search_top_k` kept hypotheses of the last level that are
        not encoded yet: u +- step on a 3 x 3 grid, yaw +- yaw_step bins."""
        cfg = self.config
        per, m = cfg.bins_per_sector, cfg.num_latents
        keep = self._select(logits[-1].reshape(-1), cfg.search_top_k)
        best = candidate_hypotheses(seen[-1], per, m)[keep]  # (k, 3)
        d = np.array([-1.0, 0.0, 1.0])
        dk = d * yaw_step if yaw_step else np.zeros(1)
        dx, dy, dyaw = np.meshgrid(d * step, d * step, dk, indexing="ij")
        offs = np.stack([dx.ravel(), dy.ravel(), dyaw.ravel()], axis=1)
        hyps = (best[:, None, :] + offs[None]).reshape(-1, 3)
        moves = np.unique(split_yaw(hyps, per)[0], axis=0)
        done = {tuple(r) for r in np.round(np.concatenate(seen), 9).tolist()}
        keys = np.round(moves, 9).tolist()
        fresh = [r for r, key in zip(moves, keys, strict=True) if tuple(key) not in done]
        return np.array(fresh).reshape(-1, 3)

    @torch.no_grad()
    def locate_radio(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, float]:
        """Eq. (14) for radio, where the operator re-synthesises the scan at a moved receiver.

        Radio has no bearing and no points to move, so the hypothesis is the receiver position
        in the beacon frame: x -> encode(rssi of the log-distance model at x), scored by g
        against the real scan, coarse (4 x radio_grid_step_m) then fine. Returns the position
        (2,), its 2x2 covariance and g.
        """
        assert obs.radio is not None and obs.beacon_xy_m is not None
        cfg, radio = self.config, obs.radio
        beacons = obs.beacon_xy_m.astype(np.float64)
        za = self.encode(obs)
        lo, hi = beacons.min(0) - 2.0, beacons.max(0) + 2.0
        step = 4 * cfg.radio_grid_step_m
        gx, gy = np.meshgrid(*(np.arange(lo[i], hi[i] + 1e-9, step) for i in range(2)))
        cands = np.stack([gx.ravel(), gy.ravel()], 1)  # (C, 2)
        seen: list[np.ndarray] = []
        all_logits: list[torch.Tensor] = []
        for level in range(2):
            if level:
                best = cands[self._select(all_logits[-1], cfg.search_top_k)]
                d = np.arange(-2, 3) * cfg.radio_grid_step_m
                ox, oy = np.meshgrid(d, d)
                offs = np.stack([ox.ravel(), oy.ravel()], 1)
                cands = np.unique((best[:, None] + offs[None]).reshape(-1, 2), axis=0)
                step = cfg.radio_grid_step_m
            rssi = scans.synth_rssi(cands, radio)  # (C, K)
            zc = self.model.encode_radio(torch.from_numpy(rssi), torch.from_numpy(obs.beacon_xy_m))
            all_logits.append(self.model.candidate_logits(za[None], zc[None])[0])
            seen.append(cands)
        cands, logits = np.concatenate(seen), torch.cat(all_logits)
        pick = (
            int(logits.argmax())
            if cfg.variant == "no_gumbel"
            else int(
                gumbel_softmax(
                    logits / cfg.gumbel_tau_end, tau=1.0, hard=True, generator=self.generator
                ).argmax()
            )
        )
        poses = np.concatenate([cands, np.zeros((len(cands), 1))], 1)
        floor = max(cfg.min_sigma_xy_m, step / math.sqrt(12))
        cov = spread_covariance(poses, logits.numpy(), poses[pick], floor, 1.0)[:2, :2]
        return cands[pick], cov, float(logits[pick] / self.model.log_score_scale.exp())

    def calibrate(
        self,
        scan_a: np.ndarray,
        scan_b: np.ndarray,
        sensor: SensorParams,
        *,
        agent_a: str = "a",
        agent_b: str = "b",
        stamp_a_s: float = 0.0,
        stamp_b_s: float = 0.0,
        refine: RefineFn | None = None,
    ) -> RelativePose:
        """Relative pose of scan b in scan a's frame (eq. 14), from two wire scans.

        Lidar: T_a_b with the search covariance; `refine` (ICP, done elsewhere) gets the two
        point sets and the estimate, and its result replaces it when it succeeds. Radio: the
        difference of the two receiver fixes in the beacon frame, theta = 0 with sigma
        `radio_yaw_sigma_rad`, provenance "gpc:radio:world_xy" (translation-only information).
        """
        obs_a, obs_b = self.observe(scan_a, sensor), self.observe(scan_b, sensor)
        meta: dict[str, Any] = dict(
            agent_a=agent_a, agent_b=agent_b, stamp_a_s=stamp_a_s, stamp_b_s=stamp_b_s
        )
        if obs_a.kind == "radio":
            pa, cov_a, ga = self.locate_radio(obs_a)
            pb, cov_b, gb = self.locate_radio(obs_b)
            cov = np.zeros((3, 3))
            cov[:2, :2] = cov_a + cov_b
            cov[2, 2] = self.config.radio_yaw_sigma_rad**2
            T = np.array([pb[0] - pa[0], pb[1] - pa[1], 0.0])
            return RelativePose(
                **meta,
                T_a_b=T,
                cov_xyt=cov,
                confidence=min(ga, gb),
                provenance="gpc:radio:world_xy",
            )
        result = self.search(self.encode(obs_a), obs_b)
        T, cov, provenance = result.T_a_b, result.cov_xyt, f"gpc:{obs_a.kind}"
        if refine is not None:
            assert obs_a.points is not None and obs_b.points is not None
            refined = refine(obs_a.points, obs_b.points, T)
            if refined is not None:
                T, cov = refined
                provenance += "+icp"
        return RelativePose(
            **meta,
            T_a_b=np.asarray(T, float),
            cov_xyt=np.asarray(cov, float),
            confidence=result.confidence,
            provenance=provenance,
            extras={"search_candidates": float(len(result.poses))},
        )


def candidate_hypotheses(moves: np.ndarray, per_sector: int, sectors: int) -> np.ndarray:
    """(U, 3) moves (u_x, u_y, n) -> (U * M, 3) hypotheses (u_x, u_y, n + k A / M), row-major
    as `ring_logits(...).reshape(-1)`."""
    k = np.arange(sectors) * per_sector
    hyps = np.repeat(moves, sectors, axis=0)
    hyps[:, 2] += np.tile(k, len(moves))
    return hyps


def spread_covariance(
    poses: np.ndarray, logits: np.ndarray, center: np.ndarray, floor_xy_m: float, floor_rad: float
) -> np.ndarray:
    """Covariance of the candidate distribution softmax(logits) around `center`, (3, 3).

    The yaw residual is wrapped; the floor (the grid's resolution) keeps it positive definite
    when the distribution collapses on one candidate.
    """
    p = np.exp(logits - logits.max())
    p /= p.sum()
    d = poses - center
    d[:, 2] = wrap_angle(d[:, 2])
    cov = (p[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0)
    return cov + np.diag([floor_xy_m**2, floor_xy_m**2, floor_rad**2])
