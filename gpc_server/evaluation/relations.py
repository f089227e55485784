"""The relation metric of Kummerle et al. 2009 on a CARMEN log's `.relations` file.

Each relation gives the true pose of the robot at t2 in its frame at t1. The error of an estimate
is e = T_rel^-1 (T_est(t1)^-1 T_est(t2)); the metric is the mean and std of |e_xy| (m) and |e_yaw|
(deg) over the relations. Relations between two agents of a split log that are still in
different frames cannot be scored and are counted apart. `by_pair` breaks the figures down by
agent ("r3": both scans on r3) and agent pair ("r0-r3"): one bent or falsely merged agent shows
there (split Intel, session 19: r3 0.118 m and r0-r3 0.91 m; r0, r1, r2, r0-r1 and r0-r2
0.016-0.035 m).
"""

from __future__ import annotations

from dataclasses import dataclass, field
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
    # per matched relation: its agent ("r3") or agent pair ("r0-r3"), and whether it was scored
    pair: tuple[str, ...] = ()
    scored: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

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
            "by_pair": self.by_pair(),
        }

    def by_pair(self) -> dict[str, dict[str, Any]]:
        """Per agent and agent pair: relations, how many were scored, and their errors."""
        names = np.array(self.pair, dtype=object)
        scored_names = names[self.scored]
        out = {}
        for name in sorted(set(self.pair)):
            t = self.trans_err_m[scored_names == name]
            r = self.rot_err_deg[scored_names == name]
            out[name] = {
                "relations": int(np.sum(names == name)),
                "scored": len(t),
                "trans_err_mean_m": float(t.mean()) if len(t) else None,
                "trans_err_max_m": float(t.max()) if len(t) else None,
                "rot_err_mean_deg": float(r.mean()) if len(r) else None,
            }
        return out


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

    trans, rot, unscored, pairs, scored = [], [], 0, [], []
    for a, b, rel in zip(index_a, index_b, T_a_b, strict=True):
        (frame_a, pa), (frame_b, pb) = pose(int(a)), pose(int(b))
        agents = sorted({keys[int(a)][0], keys[int(b)][0]})
        pairs.append("-".join(agents))
        scored.append(frame_a == frame_b)
        if frame_a != frame_b:
            unscored += 1
            continue
        e = se2.between(rel, se2.between(pa, pb))
        trans.append(float(np.hypot(e[0], e[1])))
        rot.append(float(np.degrees(abs(e[2]))))
    return RelationErrors(
        np.array(trans), np.array(rot), unscored, unmatched, tuple(pairs), np.array(scored, bool)
    )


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
