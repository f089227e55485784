"""`gpc import bag`: the Intel ROS 1 bag into a run log, read back and replayed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from api.errors import DatasetError
from gpc_server.cli import app
from gpc_server.config import GPCConfig
from gpc_server.datasets.rosbag import read_bag
from gpc_server.replay import replay
from gpc_server.runlog import read_run_log


@pytest.fixture(scope="module")
def intel_bag(data_cfg: GPCConfig) -> Path:
    return Path(data_cfg.data_dir) / "intel" / "intel.sort.bag"


def test_import_bag_cli_writes_a_replayable_run_log(intel_bag: Path, tmp_path: Path) -> None:
    out = tmp_path / "intel.gpclog"
    cmd = ["import", "bag", str(intel_bag), "--scan-topic", "/scan", "--odom-topic", "/odom"]
    result = CliRunner().invoke(app, [*cmd, "--out", str(out)])
    assert result.exit_code == 0, result.output
    run = read_run_log(out)
    assert len(run.packets) == 13630  # 13631 scans, one outside the odometry span or repeated
    spec = run.header.agents[0]
    assert spec.sensor.kind == "lidar2d" and spec.sensor.num_beams == 180
    assert spec.sensor.angle_min_rad == pytest.approx(-np.pi / 2)
    assert spec.sensor.angle_increment_rad == pytest.approx(np.pi / 179)
    stamps = np.array([p.stamp_s for p in run.packets])
    assert stamps[0] == 0.0 and np.all(np.diff(stamps) > 0)
    steps = np.array([np.hypot(p.odometry.dx_m, p.odometry.dy_m) for p in run.packets[1:]])  # type: ignore[union-attr, arg-type]
    assert np.median(steps) < 0.5  # metres between scans of a walking-speed robot
    ranges = run.packets[100].scan.ranges_m  # type: ignore[union-attr]
    assert ranges is not None and 0.0 < float(np.median(ranges)) < 50.0
    res = replay(run, "dead-reckoning", GPCConfig())
    assert len(res.result.estimates["robot"]) == 13630


def test_import_bag_names_the_topics_it_has(intel_bag: Path) -> None:
    with pytest.raises(DatasetError, match=r"/scan \(sensor_msgs/msg/LaserScan\)"):
        read_bag(intel_bag, scan_topic="/laser", odom_topic="/odom")
    result = CliRunner().invoke(app, ["import", "bag", "nowhere.bag", "--out", "x.gpclog"])
    assert result.exit_code == 2 and "not found" in result.output
