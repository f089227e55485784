"""The truth-free odometry noise fit of MRCLAM (`gpc_server.datasets.mrclam_innovations`):
seeded synthetic robots whose odometry is noisier than the model, the shipped calibration file,
and the forward filter on a slice of Dataset 6."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from api.schemas import OdometryNoise
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.datasets import mrclam as mrclam_loader
from gpc_server.datasets.mrclam_calibration import (
    CALIBRATION_FILE,
    read_calibration,
    write_calibration,
)
from gpc_server.datasets.mrclam_innovations import (
    CrossCheck,
    RobotSeries,
    RobotSightings,
    cross_check,
    cross_nis_at,
    fit_odometry_factor,
    forward_filter,
    increment_covariances,
    median_ratio,
    scale_noise,
)
from gpc_server.odometry import unicycle_delta

# constant sigmas: a model proportional to the measured speed would be evaluated at noisy speeds
NOISE = OdometryNoise(v_frac=0.0, omega_frac=0.0, v_floor_mps=0.03, omega_floor_radps=0.08)
MARKS = np.array([[x, y] for x in (0.0, 2.5, 5.0) for y in (-4.0, -1.0, 2.0, 5.0)])


def _robot(
    rng: np.random.Generator, start: np.ndarray, n: int, true_factor: float, phase: float
) -> tuple[RobotSeries, np.ndarray]:
    """One robot wandering for n ticks of 0.1 s; its logged twist carries white noise of
    `true_factor` times NOISE's sigmas; landmarks within 4 m and 0.6 rad of the camera axis
    are seen at 10 % of the ticks. Returns its series and its true poses."""
    dt = 0.1
    t = np.arange(n - 1) * dt
    v = 0.12 + 0.05 * np.sin(t / 7.0 + phase)
    w = 0.35 * np.sin(t / 4.0 + phase)
    poses = np.zeros((n, 3))
    poses[0] = start
    for k in range(n - 1):
        poses[k + 1] = se2.compose(poses[k], unicycle_delta(v[k], w[k], dt))
    sv = true_factor * (NOISE.v_frac * np.abs(v) + NOISE.v_floor_mps)
    sw = true_factor * (NOISE.omega_frac * np.abs(w) + NOISE.omega_floor_radps)
    tw = np.column_stack([v + rng.normal(0, 1, n - 1) * sv, w + rng.normal(0, 1, n - 1) * sw])
    tw = np.column_stack([tw, np.full(n - 1, dt)])
    rows: list[tuple[float, ...]] = []
    last: dict[int, float] = {}
    for k in range(n):
        c, s = np.cos(poses[k, 2]), np.sin(poses[k, 2])
        for j, mark in enumerate(MARKS):
            d = mark - poses[k, :2]
            px, py = c * d[0] + s * d[1], -s * d[0] + c * d[1]
            r, b = float(np.hypot(px, py)), float(np.arctan2(py, px))
            if r > 4.0 or abs(b) > 0.6 or rng.random() > 0.1:
                continue
            sr = 0.02 + 0.01 * r
            gap = k * dt - last.get(j, -np.inf)
            last[j] = k * dt
            z = (r + rng.normal(0, sr), b + rng.normal(0, 0.01))
            rows.append((k, *mark, *z, sr, 0.01, gap))
    arr = np.array(rows)
    series = RobotSeries(
        agent_id="r",
        stamps_s=np.arange(n) * dt,
        increments=unicycle_delta(tw[:, 0], tw[:, 1], tw[:, 2]),
        twists=tw,
        tick=arr[:, 0].astype(int),
        landmark_xy=arr[:, 1:3],
        z=arr[:, 3:5],
        sigma=arr[:, 5:7],
        gap_s=arr[:, 7],
    )
    return series, poses


def _fleet(seed: int, true_factor: float, n: int = 2400) -> CrossCheck:
    """Three synthetic robots and their robot-to-robot sightings (every 5th tick, within 5 m,
    sigmas 0.03 m + 1 % and 0.01 rad)."""
    rng = np.random.default_rng(seed)
    starts = [np.array([1.0, -2.0, 0.3]), np.array([3.5, 1.0, 2.0]), np.array([2.0, 3.5, -1.5])]
    phases = (0.0, 2.0, 4.0)
    robots = [_robot(rng, s, n, true_factor, ph) for s, ph in zip(starts, phases, strict=True)]
    rows = []
    for k in range(0, n, 5):
        for a, (_, pa) in enumerate(robots, start=1):
            for b, (_, pb) in enumerate(robots, start=1):
                if a == b:
                    continue
                rel = se2.between(pa[k], pb[k])
                r, bearing = float(np.hypot(rel[0], rel[1])), float(np.arctan2(rel[1], rel[0]))
                if r > 5.0:
                    continue
                sr = 0.03 + 0.01 * r
                rows.append((a, b, k, r + rng.normal(0, sr), bearing + rng.normal(0, 0.01), sr))
    arr = np.array(rows)
    sightings = RobotSightings(
        observer=arr[:, 0].astype(int),
        target=arr[:, 1].astype(int),
        tick=arr[:, 2].astype(int),
        z=arr[:, 3:5],
        sigma=np.column_stack([arr[:, 5], np.full(len(arr), 0.01)]),
    )
    return CrossCheck(f"seed{seed}", tuple(s for s, _ in robots), sightings)


def test_filter_of_a_consistent_model_gives_chi2_nis() -> None:
    """With the model equal to the truth, the cross NIS median is near chi2_2's."""
    check = _fleet(1, 1.0, n=1500)
    assert 0.7 < median_ratio(cross_nis_at(check, NOISE)) < 1.3


@pytest.mark.slow
def test_cross_nis_finds_an_odometry_noise_twice_the_model() -> None:
    """Odometry twice as noisy as the model: the model as it is reads over-confident (ratio
    about 2) and the fit finds a factor well above 1. Two 150 s fleets are a small sample (a
    filter's error persists for seconds, so 1300 sightings are far fewer independent ones):
    seeds 2 and 3 give 1.64 (per fleet ratio at the true factor 0.89 / 0.64)."""
    checks = [_fleet(2, 2.0, n=1500), _fleet(3, 2.0, n=1500)]
    fit = fit_odometry_factor(checks, NOISE)
    assert fit.ratio[0] > 1.6  # factor 1: over-confident
    assert 1.4 < fit.factor < 2.6
    assert 0.9 < fit.ratio_at_factor < 1.1
    assert fit.sightings > 1000


def test_filter_restarts_when_it_loses_track() -> None:
    """A filter started on the wrong landmark assignment (every sighting of the first 10 s
    moved to another landmark) gates what follows and restarts from the sightings alone."""
    check = _fleet(4, 1.0, n=1200)
    s = check.series[0]
    early = s.tick < 100
    wrong = s.landmark_xy.copy()
    wrong[early] = wrong[early][:, ::-1] + np.array([1.5, 0.0])
    bad = RobotSeries(**{**s.__dict__, "landmark_xy": wrong})
    out = forward_filter(bad, increment_covariances(bad, NOISE))
    assert out.restarts >= 1
    late = out.stamp_s > 60.0
    assert np.mean(out.fused[late]) > 0.9


def test_the_loader_uses_the_calibration_file(tmp_path: Path) -> None:
    """The shipped file names the command that wrote it, and the loader's defaults are its
    values; a file written and read back is the same calibration."""
    cal = read_calibration()
    assert cal.command.startswith("gpc calibrate mrclam")
    assert cal.camera == mrclam_loader.CAMERA
    assert cal.odometry_lag_s == mrclam_loader.ODOMETRY_LAG_S
    assert mrclam_loader.DEFAULTS["odo_sigma"] == cal.odometry_sigma_factor
    assert cal.odometry_sigma_factor > 1.0  # the model fitted over 1 s is over-confident
    path = write_calibration(cal, tmp_path / "cal.json")
    assert read_calibration(path) == cal
    assert CALIBRATION_FILE.is_file()


def test_loader_scales_the_odometry_noise_by_the_calibrated_factor(data_cfg: GPCConfig) -> None:
    run = load_dataset("mrclam:6,duration=2", data_cfg)
    k = read_calibration().odometry_sigma_factor
    noise = run.header.agents[0].odometry_noise
    assert noise.v_frac == pytest.approx(k * mrclam_loader.ODOMETRY_NOISE.v_frac)
    assert noise.omega_floor_radps == pytest.approx(
        k * mrclam_loader.ODOMETRY_NOISE.omega_floor_radps
    )
    one = load_dataset("mrclam:6,duration=2,odo_sigma=1", data_cfg).header.agents[0]
    assert one.odometry_noise == mrclam_loader.ODOMETRY_NOISE


@pytest.mark.slow
def test_dataset_6_slice_filters_track_and_the_cross_nis_falls_with_the_factor(
    data_cfg: GPCConfig,
) -> None:
    """On Dataset 6's first 200 s the five landmark filters keep track (no restart, under 2 %
    of sightings gated), and the robot-to-robot cross NIS falls as the odometry sigmas grow."""
    run = load_dataset("mrclam:6,duration=200", data_cfg)
    check = cross_check("6", run, mrclam_loader.CAMERA)
    for s in check.series:
        out = forward_filter(s, increment_covariances(s, mrclam_loader.ODOMETRY_NOISE))
        assert out.restarts == 0
        assert np.mean(~out.fused[np.isfinite(out.nis)]) < 0.02
    low = median_ratio(cross_nis_at(check, mrclam_loader.ODOMETRY_NOISE))
    high = median_ratio(cross_nis_at(check, scale_noise(mrclam_loader.ODOMETRY_NOISE, 3.0)))
    assert high < low
    assert np.isfinite(low) and np.isfinite(high)
