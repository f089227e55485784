"""`g2o:NAME`: the odometry chain as a run log, and the whole graph for batch solving."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from api.errors import DatasetError
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.datasets.g2o import g2o_problem
from gpc_server.replay import replay
from graph.batch import solve_lm
from graph.g2o import poses_xyt


def test_intel_chain_as_a_run_log(data_cfg: GPCConfig) -> None:
    run = load_dataset("g2o:intel", data_cfg)
    assert len(run.packets) == 1728
    assert run.header.meta.config["loop_closures"] == 2512 - 1727
    assert run.packets[0].odometry is None and run.packets[1].odometry is not None
    odo = run.packets[1].odometry  # the file's first EDGE_SE2, 0 -> 1
    assert (odo.dx_m, odo.dy_m, odo.dtheta_rad) == pytest.approx((0.144012, -0.004462, -0.017453))
    assert np.all(np.diff([p.stamp_s for p in run.packets]) > 0)
    res = replay(run, "dead-reckoning", data_cfg)
    assert res.metrics is None and len(res.result.estimates["robot"]) == 1728


def test_intel_batch_solve_reduces_the_error(data_cfg: GPCConfig) -> None:
    problem = g2o_problem("intel", data_cfg)
    result = solve_lm(problem)
    assert result.chi2 < 0.1 * result.initial_chi2
    assert poses_xyt(result.values).shape == (1728, 3)


def test_3d_graphs_are_batch_only(data_cfg: GPCConfig) -> None:
    with pytest.raises(DatasetError, match="3D graph"):
        load_dataset("g2o:smallGrid3D", data_cfg)
    assert g2o_problem("smallGrid3D", data_cfg).initial.size() == 125
    with pytest.raises(DatasetError, match="not found"):
        load_dataset("g2o:nowhere", data_cfg)


def test_a_missing_name_lists_what_the_data_directory_holds(
    data_cfg: GPCConfig, tmp_path: Path
) -> None:
    with pytest.raises(DatasetError) as missing:
        load_dataset("mrclam:99", data_cfg)
    assert all(f"MRCLAM_Dataset{n}" in str(missing.value) for n in (1, 2, 6))
    with pytest.raises(DatasetError, match=r"there: carmen:intel"):
        load_dataset("carmen:nosuch", data_cfg)
    nowhere = GPCConfig(data_dir=tmp_path / "absent")  # no data directory at all: where to point
    with pytest.raises(DatasetError, match="set GPC_DATA_DIR"):
        load_dataset("mrclam:1", nowhere)
    with pytest.raises(DatasetError, match="set GPC_DATA_DIR"):
        load_dataset("carmen:intel", nowhere)
