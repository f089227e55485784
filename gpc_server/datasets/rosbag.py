"""A ROS bag (ROS 1 `.bag` or a ROS 2 folder / `.db3` / `.mcap`) with a 2D laser and odometry
as a one-agent run log; read with the `rosbags` package, no ROS installation needed.

One packet per `sensor_msgs/LaserScan` (header stamps, seconds since the first scan): the scan
(`ranges_m`, NaN, inf and out-of-limit beams as 0.0 = no return) and the body-frame odometry
increment since the previous scan, from the `nav_msgs/Odometry` poses interpolated at the two
scan stamps. Scans outside the odometry's time span are dropped. No ground truth.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from api.errors import DatasetError, MissingDependencyError
from api.schemas import AgentSpec, Lidar2DParams, MeasurementPacket, Odometry, Scan
from gpc_server import se2
from gpc_server.datasets.common import STAMP_DECIMALS, interpolate_poses
from gpc_server.runlog import RunHeader, RunLog, RunMeta
from gpc_server.trajectory import quat_xyzw_to_yaw

_log = logging.getLogger(__name__)


def _stamp_s(msg: Any) -> float:
    return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)


def _read(path: Path, scan_topic: str, odom_topic: str) -> tuple[list[Any], np.ndarray]:
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
    except ImportError as exc:  # pragma: no cover - a dependency of gpc
        raise MissingDependencyError("reading bags needs rosbags: pip install rosbags") from exc
    scans: list[Any] = []
    odom: list[tuple[float, float, float, float]] = []
    try:
        reader = AnyReader([path])
        reader.open()
    except AnyReaderError as exc:
        raise DatasetError(
            f"{path} is not a bag rosbags can read ({exc}): give a ROS1 .bag file or a ROS2 bag "
            "folder (metadata.yaml with .db3 or .mcap)"
        ) from exc
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        for topic in (scan_topic, odom_topic):
            if topic not in topics:
                raise DatasetError(
                    f"{path} has no topic {topic!r}; its topics: "
                    + ", ".join(f"{t} ({m})" for t, m in sorted(topics.items()))
                )
        wanted = [c for c in reader.connections if c.topic in {scan_topic, odom_topic}]
        for conn, _, raw in reader.messages(connections=wanted):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            if conn.topic == scan_topic:
                scans.append(msg)
            else:
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                yaw = float(quat_xyzw_to_yaw(np.array([q.x, q.y, q.z, q.w])))
                odom.append((_stamp_s(msg), p.x, p.y, yaw))
    finally:
        reader.close()
    return scans, np.array(sorted(odom)).reshape(-1, 4)


def read_bag(
    path: str | Path, *, scan_topic: str, odom_topic: str, agent_id: str = "robot"
) -> RunLog:
    """The run log of one bag (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"bag {path} not found")
    scans, odom = _read(path, scan_topic, odom_topic)
    if not scans or len(odom) < 2:
        raise DatasetError(f"{path}: needs scans on {scan_topic} and odometry on {odom_topic}")
    scans.sort(key=_stamp_s)
    stamps = np.array([_stamp_s(s) for s in scans])
    keep = (stamps >= odom[0, 0]) & (stamps <= odom[-1, 0])
    keep[1:] &= np.diff(stamps) > 0  # one packet per stamp
    scans, stamps = [s for s, k in zip(scans, keep, strict=True) if k], stamps[keep]
    first = scans[0]
    params = Lidar2DParams(
        num_beams=len(first.ranges),
        angle_min_rad=float(first.angle_min),
        angle_increment_rad=float(first.angle_increment),
        range_min_m=max(float(first.range_min), 0.0),
        range_max_m=float(first.range_max),
    )
    poses, valid = interpolate_poses(odom[:, 0], odom[:, 1:], stamps, max_gap_s=np.inf)
    assert valid.all()
    deltas = se2.between(poses[:-1], poses[1:])  # (n-1, 3) body increments
    t0 = float(stamps[0])
    run = RunLog(
        header=RunHeader(
            meta=RunMeta(
                dataset=f"bag:{path.name}",
                description=f"ROS bag {path.name}: {len(scans)} scans on {scan_topic}, odometry "
                f"on {odom_topic}",
                config={"t0_s": t0, "scans_dropped": int((~keep).sum())},
            ),
            agents=[AgentSpec(agent_id=agent_id, sensor=params)],
        )
    )
    for k, msg in enumerate(scans):
        ranges = np.asarray(msg.ranges, dtype=np.float32)
        if ranges.size != params.num_beams:
            raise DatasetError(
                f"{path}: scan {k} has {ranges.size} beams, the first had {params.num_beams}"
            )
        ok = np.isfinite(ranges) & (ranges >= params.range_min_m) & (ranges <= params.range_max_m)
        odo = None
        if k > 0:
            d = deltas[k - 1]
            odo = Odometry(dx_m=float(d[0]), dy_m=float(d[1]), dtheta_rad=float(d[2]))
        run.packets.append(
            MeasurementPacket(
                agent_id=agent_id,
                seq=k,
                stamp_s=round(float(stamps[k]) - t0, STAMP_DECIMALS),
                odometry=odo,
                scan=Scan(kind="lidar2d", ranges_m=np.where(ok, ranges, 0.0).astype(np.float32)),
            )
        )
    _log.info("%s: %d packets (%d scans dropped)", path, len(run.packets), int((~keep).sum()))
    return run
