"""carmen:NAME loader: text dump parsing, relations matched by stamp, split into agents."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from api.errors import DatasetError
from api.schemas import OdometryNoise
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.datasets.carmen import (
    INTEL_ODOMETRY_NOISE,
    load_carmen_log,
    load_carmen_relations,
    measure_odometry_noise,
    to_run_log,
)
from gpc_server.methods import run_method

REAL = Path(__file__).resolve().parents[2] / "shared" / "data"


def _write_tiny_log(root: Path, name: str = "tiny") -> np.ndarray:
    """6 scans of 4 beams at t = 100.0 .. 100.5 and odometry moving 0.1 m and 0.05 rad a step."""
    folder = root / name
    folder.mkdir()
    odom = np.array([[100.0 + 0.1 * k, 0.1 * k, 0.0, 0.05 * k] for k in range(7)])
    lines = ["# tiny"]
    for k in range(6):
        lines.append("ODOM " + " ".join(f"{v:.6f}" for v in odom[k]))
        ranges = [1.0 + k, 2.0, 80.0, 0.5]  # 80.0 = range_max: no return
        lines.append(
            f"SCAN {100.0 + 0.1 * k:.6f} -1.5 1.0 0.1 80.0 4 " + " ".join(map(str, ranges))
        )
    lines.append("ODOM " + " ".join(f"{v:.6f}" for v in odom[6]))
    with gzip.open(folder / f"{name}.scans_odom.txt.gz", "wt") as f:
        f.write("\n".join(lines) + "\n")
    rel = ["100.0000 100.2004 0.2 0.0 0 0 0 0.1", "100.1 100.9 0 0 0 0 0 0"]  # second: no scan
    (folder / f"{name}.relations").write_text("\n".join(rel) + "\n")
    return odom


def test_text_dump_becomes_a_run_with_odometry_increments(tmp_path):
    odom = _write_tiny_log(tmp_path)
    cfg = GPCConfig(data_dir=tmp_path)
    run = load_dataset("carmen:tiny", cfg)
    assert len(run.packets) == 6 and run.header.agents[0].sensor.num_beams == 4
    first = run.packets[0]
    assert first.stamp_s == 0.0 and first.odometry is None
    np.testing.assert_array_equal(first.scan.values(), [1.0, 2.0, 0.0, 0.5])
    d = run.packets[1].odometry
    np.testing.assert_allclose(
        [d.dx_m, d.dy_m, d.dtheta_rad], se2.between(odom[0, 1:], odom[1, 1:]), atol=1e-9
    )


def test_relations_match_scans_within_a_millisecond(tmp_path):
    _write_tiny_log(tmp_path)
    cfg = GPCConfig(data_dir=tmp_path)
    log = load_carmen_log("tiny", cfg)
    rel = load_carmen_relations("tiny", cfg, log)
    assert rel.index_a.tolist() == [0] and rel.index_b.tolist() == [2] and rel.unmatched == 1
    np.testing.assert_allclose(rel.T_a_b[0], [0.2, 0.0, 0.1])


def test_split_makes_agents_in_unknown_frames(tmp_path):
    _write_tiny_log(tmp_path)
    run = load_dataset("carmen:tiny,split=2", GPCConfig(data_dir=tmp_path))
    assert [a.agent_id for a in run.header.agents] == ["r0", "r1"]
    assert all(a.start_pose is None for a in run.header.agents)
    r1 = [p for p in run.packets if p.agent_id == "r1"]
    assert [p.seq for p in r1] == [0, 1, 2] and r1[0].stamp_s == 0.0


def test_missing_log_names_the_data_dir(tmp_path):
    with pytest.raises(DatasetError, match="GPC_DATA_DIR"):
        load_dataset("carmen:nothere", GPCConfig(data_dir=tmp_path))


@pytest.mark.skipif(not (REAL / "intel").is_dir(), reason="no Intel log in the data directory")
def test_intel_log_and_every_relation_match():
    cfg = GPCConfig(data_dir=REAL)
    log = load_carmen_log("intel", cfg)
    rel = load_carmen_relations("intel", cfg, log)
    assert log.ranges_m.shape[1] == 180 and len(rel.index_a) == 2984 and rel.unmatched == 0


@pytest.mark.skipif(not (REAL / "intel").is_dir(), reason="no Intel log in the data directory")
def test_intel_odometry_noise_is_the_one_measured_on_its_short_relations():
    cfg = GPCConfig(data_dir=REAL)
    log = load_carmen_log("intel", cfg)
    fit = measure_odometry_noise(log, load_carmen_relations("intel", cfg, log))
    assert fit.relations > 1000
    assert fit.noise == INTEL_ODOMETRY_NOISE
    run = load_dataset("carmen:intel", cfg)
    assert run.header.agents[0].odometry_noise == INTEL_ODOMETRY_NOISE


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / "intel").is_dir(), reason="no Intel log in the data directory")
def test_intel_odometry_chain_stays_solvable_in_isam2():
    """Regression (issue 3's open bug): the plain odometry chain of the Intel log stopped iSAM2
    with IndeterminateLinearSystem at keyframe ~1665 under the default OdometryNoise (3-5x
    tighter than measured; Hessian condition 2.9e11); with the measured noise it completes.
    The wheels' chain, so `fusion.odometry_source=wheel` (the default scan-icp would replace it)."""
    cfg = GPCConfig(data_dir=REAL, fusion={"odometry_source": "wheel"})
    log = load_carmen_log("intel", cfg)
    with pytest.raises(RuntimeError, match="Indeterminate"):
        run_method("odom-range", to_run_log(log, odometry_noise=OdometryNoise()), cfg)
    res = run_method("odom-range", to_run_log(log), cfg)
    assert len(res.estimates["robot"].stamps_s) == len(log.scan_stamps_s)
    assert res.stats["counts"]["keyframes"] > 1700


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / "intel").is_dir(), reason="no Intel log in the data directory")
def test_laser_slam_on_the_first_2000_intel_scans_beats_its_wheels_and_scan_matching():
    """laser-slam on a slice (2000 scans, 246 relations inside it): relation error a fraction of
    dead reckoning's and below the published scan-matching error (0.220 m)."""
    import dataclasses

    from gpc_server.datasets.carmen import scan_keys
    from gpc_server.evaluation.relations import relation_errors

    cfg = GPCConfig(data_dir=REAL)
    full = load_carmen_log("intel", cfg)
    rel = load_carmen_relations("intel", cfg, full)
    n = 2000
    log = dataclasses.replace(
        full,
        scan_stamps_s=full.scan_stamps_s[:n],
        ranges_m=full.ranges_m[:n],
        odom_xyt=full.odom_xyt[:n],
    )
    inside = rel.index_b < n
    run = to_run_log(log)
    keys = scan_keys(log)

    def error(method: str) -> float:
        est = run_method(method, run, cfg).estimates
        e = relation_errors(est, keys, rel.index_a[inside], rel.index_b[inside], rel.T_a_b[inside])
        return float(e.trans_err_m.mean())

    slam, dr = error("laser-slam"), error("dead-reckoning")
    assert inside.sum() > 200
    assert slam < 0.2 * dr and slam < 0.1


def test_the_real_log_of_bench_frontend_is_checked_whole(tmp_path):
    """`--real` names a CARMEN log whose folder holds its scans and its relations; each missing
    part is named before the benchmark's minutes of simulated pairs."""
    from gpc_server.frontend.bench import real_log_name

    cfg = GPCConfig(data_dir=tmp_path)
    (tmp_path / "lab").mkdir()
    with pytest.raises(DatasetError, match="lab.relations not found"):
        real_log_name("carmen:lab", cfg)
    (tmp_path / "lab" / "lab.relations").write_text("")
    with pytest.raises(DatasetError, match="neither lab.scans_odom.txt.gz nor lab.sort.bag"):
        real_log_name("lab", cfg)
    (tmp_path / "lab" / "lab.sort.bag").write_bytes(b"")
    assert real_log_name("lab", cfg) == real_log_name("carmen:lab", cfg) == "lab"
    with pytest.raises(DatasetError, match="carmen:NAME"):
        real_log_name("mrclam:1", cfg)
