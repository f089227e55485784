"""The pose-graph benchmarks (g2o) as run logs and batch problems: `g2o:NAME`.

NAME is a file of `<data_dir>/pose_graphs/` without `.g2o.gz` (intel, manhattan, M3500,
city10000, and the 3D ones; see its `SOURCE.md`).

- `load_g2o_run` (the registry entry, 2D graphs only): one agent `robot` whose packets carry the
  odometry chain, the edges i -> i+1, as body-frame deltas, one packet per vertex at stamp
  i * 1 s; the loop closures are not packets (the wire schema has no slot for them) and are
  counted in `RunMeta.config`. No ground truth.
- `g2o_problem`: the whole graph, loop closures included, for batch solving
  (`graph.batch.solve_lm` / `solve_gnc`), through `graph.g2o.load_g2o`. 3D graphs load here.

Odometry noise of the run log: the median sigma of the chain's noise models (as
`gtsam.readG2o` reads the information matrices), in the delta form of `odometry_increment`
(sigma = 0.1 * floor). Edges of other kinds (landmarks) are batch-only, like the loops.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from api.errors import DatasetError
from api.schemas import AgentSpec, Lidar2DParams, MeasurementPacket, Odometry, OdometryNoise
from gpc_server.config import GPCConfig
from gpc_server.datasets.common import data_path
from gpc_server.runlog import RunHeader, RunLog, RunMeta

if TYPE_CHECKING:
    from graph.batch import BatchProblem

_log = logging.getLogger(__name__)


def g2o_path(name: str, cfg: GPCConfig) -> Path:
    if not name:
        raise DatasetError("g2o needs a graph name, e.g. g2o:intel (a file of pose_graphs/)")
    return data_path(cfg, "pose_graphs", f"{name}.g2o.gz")


def g2o_problem(name: str, cfg: GPCConfig) -> BatchProblem:
    """The whole graph (2D or 3D) with its first pose pinned, ready for `graph.batch`."""
    from graph.g2o import is_3d_g2o, load_g2o

    path = g2o_path(name, cfg)
    return load_g2o(path, is_3d=is_3d_g2o(path))


def load_g2o_run(arg: str, cfg: GPCConfig) -> RunLog:
    """The odometry chain of a 2D g2o graph as a one-agent run log (module docstring)."""
    import gtsam

    from graph.g2o import is_3d_g2o, load_g2o

    path = g2o_path(arg, cfg)
    if is_3d_g2o(path):
        raise DatasetError(
            f"g2o:{arg} is a 3D graph: it has no planar run log; solve it in batch with "
            "gpc_server.datasets.g2o.g2o_problem"
        )
    graph = load_g2o(path, prior_sigma=None).graph  # gtsam.readG2o's BetweenFactorPose2s
    chain: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    loops = 0
    for k in range(graph.size()):
        factor = graph.at(k)
        keys = factor.keys()
        if isinstance(factor, gtsam.BetweenFactorPose2) and keys[1] == keys[0] + 1:
            z = factor.measured()
            chain[keys[1]] = (np.array([z.x(), z.y(), z.theta()]), factor.noiseModel().sigmas())
        else:
            loops += 1
    if not chain:
        raise DatasetError(f"g2o:{arg} has no odometry chain (edges i -> i+1)")
    first, last = min(chain) - 1, max(chain)
    sigmas = np.median(np.array([s for _, s in chain.values()]), axis=0)
    noise = OdometryNoise(
        v_frac=0.0,
        omega_frac=0.0,
        v_floor_mps=10.0 * float(sigmas[:2].max()),
        omega_floor_radps=10.0 * float(sigmas[2]),
    )
    spec = AgentSpec(agent_id="robot", sensor=Lidar2DParams(), odometry_noise=noise)
    run = RunLog(
        header=RunHeader(
            meta=RunMeta(
                dataset=f"g2o:{arg}",
                description=f"g2o pose graph {arg}: odometry chain of {last - first} edges, "
                f"{loops} loop closures (batch only)",
                dt_s=1.0,
                config={"g2o_file": str(path), "loop_closures": loops},
            ),
            agents=[spec],
        )
    )
    for seq, k in enumerate(range(first, last + 1)):
        odo = None
        if seq > 0:
            if k not in chain:
                raise DatasetError(f"g2o:{arg}: the odometry chain breaks at vertex {k}")
            d = chain[k][0]
            odo = Odometry(dx_m=float(d[0]), dy_m=float(d[1]), dtheta_rad=float(d[2]))
        run.packets.append(
            MeasurementPacket(agent_id="robot", seq=seq, stamp_s=float(seq), odometry=odo)
        )
    _log.info("g2o:%s: %d packets, %d loop closures left to batch", arg, len(run.packets), loops)
    return run
