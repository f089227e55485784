"""The relation metric of Kummerle et al. 2009 on a CARMEN log's `.relations` file.

Each relation gives the true pose of the robot at t2 in its frame at t1. The error of an estimate
is e = T_rel^-1 (T_est(t1)^-1 T_est(t2)); the metric is the mean and std of |e_xy| (m) and |e_yaw|
(deg) over the relations. Relations between two agents of a split log that are still in
different frames cannot be scored and are counted apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.datasets.carmen import (
    load_carmen_log,
    load_carmen_relations,
    scan_keys,
    to_run_log,
)
from gpc_server.datasets.common import parse_options
from gpc_server.methods import run_method
from gpc_server.trajectory import Trajectory


@dataclass(frozen=True)
class RelationErrors:
    trans_err_m: np.ndarray
    rot_err_deg: np.ndarray
    unscored: int
    unmatched: int

    def to_json(self) -> dict[str, Any]:
        t, r = self.trans_err_m, self.rot_err_deg
        return {
            "trans_err_mean_m": float(t.mean()) if len(t) else None,
            "trans_err_std_m": float(t.std()) if len(t) else None,
            "rot_err_mean_deg": float(r.mean()) if len(r) else None,
            "rot_err_std_deg": float(r.std()) if len(r) else None,
            "relations_used": len(t),
            "relations_unscored_other_frame": self.unscored,
            "relations_unmatched": self.unmatched,
        }


def relation_errors(
    est: dict[str, Trajectory],
    keys: list[tuple[str, float]],
    index_a: np.ndarray,
    index_b: np.ndarray,
    T_a_b: np.ndarray,
    unmatched: int = 0,
) -> RelationErrors:
    """Score per-scan estimates (`keys[k]` = agent and stamp of scan k) on matched relations."""
    lookup = {
        agent: {round(s, 6): i for i, s in enumerate(traj.stamps_s)} for agent, traj in est.items()
    }

    def pose(k: int) -> tuple[str, np.ndarray]:
        agent, stamp = keys[k]
        traj = est[agent]
        return traj.frame, traj.xyt[lookup[agent][round(stamp, 6)]]

    trans, rot, unscored = [], [], 0
    for a, b, rel in zip(index_a, index_b, T_a_b, strict=True):
        (frame_a, pa), (frame_b, pb) = pose(int(a)), pose(int(b))
        if frame_a != frame_b:
            unscored += 1
            continue
        e = se2.between(rel, se2.between(pa, pb))
        trans.append(float(np.hypot(e[0], e[1])))
        rot.append(float(np.degrees(abs(e[2]))))
    return RelationErrors(np.array(trans), np.array(rot), unscored, unmatched)


def evaluate_relations(name: str, method: str, split: int, cfg: GPCConfig) -> dict[str, Any]:
    """Replay `carmen:NAME` (split into `split` agents) through `method` and score it. `NAME`
    may end in `,source=text` or `,source=bag` (which file of the log to read; `auto`, the
    default, reads the text dump where both are present): the two differ in the last digits
    of ranges and odometry, a check that a result does not hang on them."""
    name, options = parse_options(name, {"source": "auto"}, dataset="carmen")
    log_ = load_carmen_log(name, cfg, str(options["source"]))
    relations = load_carmen_relations(name, cfg, log_)
    run = to_run_log(log_, split=split)
    res = run_method(method, run, cfg)
    errors = relation_errors(
        res.estimates,
        scan_keys(log_, split),
        relations.index_a,
        relations.index_b,
        relations.T_a_b,
        relations.unmatched,
    )
    return {
        "dataset": f"carmen:{name}",
        "source": options["source"],
        "split": split,
        "method": method,
        **errors.to_json(),
        "stats": res.stats,
    }
