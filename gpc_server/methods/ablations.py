"""The GPC ablations of the paper's Tables 3-4 (sect. 5.4), one component removed at a time.

- `gpc-no-gestalt`: random candidate matching instead of the gestalt calibrator (the shipped
  weights, `model.variant=no_gestalt` at inference: `frontend_model/calibrator.py`).
- `gpc-no-gumbel`: greedy argmax over the candidates instead of the Gumbel-softmax relaxation of
  eq. (14) (shipped weights, `model.variant=no_gumbel`).
- `gpc-no-perceiver`: a small circular CNN (`frontend_model.model.RingCNN`) instead of the
  Perceiver of eq. (5)-(7), with its own weights `frontend_model/weights/gpc_no_perceiver.pt`
  trained by the same recipe (`gpc train --variant no_perceiver`).
- `gpc-no-map`: the same front-end, but "a simple averaging strategy" instead of the MAP pose
  estimator of sect. 4.3 (eq. 16-19): `NoMapAveraging`.

The first three keep GPC's pose estimator (iSAM2 over odometry, ranges, ICP within a merged
frame and the front-end's relative poses) and change only the front-end, so their rows isolate
the front-end component. Since the front-end only associates agents in *different* graph frames
(`gpc_server/frontend/pipeline.py`), on episodes where every agent registers its start pose
(the paper's eq. 4, `sim.known_start=all`, what `gpc eval table1` runs) it has nothing to do
and the three rows equal GPC's; `gpc eval ablation` therefore runs them on unknown start frames
(`eval.frontend_known_start`, default one anchored agent) and scores the merged fraction
(`gpc_server/evaluation/runner.py`, docs/evaluation.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from api.schemas import AgentSpec, MeasurementPacket
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.methods.baselines.common import SyncedFleet, gate_threshold, predict_pose
from gpc_server.odometry import odometry_increment
from gpc_server.runlog import RunMeta
from graph.types import RelativePoseMeasurement, to_stamp_us


def no_gestalt(meta: RunMeta, cfg: GPCConfig) -> Any:
    from gpc_server.frontend.pipeline import make_gpc_estimator

    return make_gpc_estimator(meta, cfg, variant="no_gestalt")


def no_gumbel(meta: RunMeta, cfg: GPCConfig) -> Any:
    from gpc_server.frontend.pipeline import make_gpc_estimator

    return make_gpc_estimator(meta, cfg, variant="no_gumbel")


def no_perceiver(meta: RunMeta, cfg: GPCConfig) -> Any:
    """Method `gpc` with the CNN-encoder weights in place of the Perceiver's."""
    from frontend_model.train import load_default_model
    from gpc_server.frontend.pipeline import make_gpc_estimator

    return make_gpc_estimator(meta, cfg, model=load_default_model("no_perceiver"))


def fixed_gestalt_weights(meta: RunMeta, cfg: GPCConfig) -> Any:
    """Method `gpc` with the gestalt weights alpha_1..alpha_5 of eq. (8) set to
    `cfg.model.alpha_init` at inference (the Fig. 3 sweep). The shipped weights carry their own
    trained alpha, which would override `alpha_init`; here it is overwritten after loading."""
    import torch

    from frontend_model.train import load_default_model
    from gpc_server.frontend.pipeline import make_gpc_estimator

    model = load_default_model()
    alpha = torch.tensor(cfg.model.alpha_init, dtype=torch.float32).clamp_min(1e-6)
    with torch.no_grad():  # softplus^-1, as GestaltSimilarity stores alpha
        model.gestalt.alpha_raw.copy_(alpha + torch.log(-torch.expm1(-alpha)))
    return make_gpc_estimator(meta, cfg, model=model)


def no_map(meta: RunMeta, cfg: GPCConfig) -> NoMapAveraging:
    from gpc_server.frontend.pipeline import GPCFrontEnd

    return NoMapAveraging(meta, cfg, frontend=GPCFrontEnd(cfg))


def average_hypotheses(
    xyt: list[np.ndarray], cov_world: list[np.ndarray], weights: list[float]
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean of pose hypotheses (circular mean for the heading) and the covariance
    sum_k w_k P_k (weights normalised to 1).

    For estimates x_k = x + e_k with cov(e_k) = P_k and ANY cross-correlation, the convex
    combination's error covariance is at most sum_k w_k P_k: the difference is
    sum_{k<l} w_k w_l cov(e_k - e_l) >= 0. Averaging hypotheses that share information (a
    neighbour's pose that was itself averaged with ours) is therefore never overconfident, to
    first order, and needs no bookkeeping of the correlations the MAP estimator keeps exactly.
    """
    w = np.asarray(weights, float) / float(np.sum(weights))
    xs = np.stack(xyt)
    theta = np.arctan2(w @ np.sin(xs[:, 2]), w @ np.cos(xs[:, 2]))
    # heading residuals about the mean, so hypotheses near +-pi average correctly
    dth = np.array([se2.wrap_angle(t - theta) for t in xs[:, 2]])
    mean = np.array([w @ xs[:, 0], w @ xs[:, 1], theta + w @ dth])
    cov = np.einsum("k,kij->ij", w, np.stack(cov_world))
    return mean, 0.5 * (cov + cov.T)


class NoMapAveraging(SyncedFleet):
    """GPC-NoMAP: dead reckoning, pulled at every stamp toward the plain average of the pose
    hypotheses its measurements give, instead of the MAP estimate of eq. (18).

    Per stamp and agent i: the odometry prediction (weight 1), then one hypothesis per
    - front-end relative pose T_a_i of the GPC front-end (the same `GPCFrontEnd` as method
      `gpc`, fed the same way; like there, it only matches agents in different frames):
      x_a(t_a) (+) T_a_i, x_a(t_a) being a's estimate recorded at the keyframe stamp,
      weighted by its gestalt similarity g as in eq. (15);
    - inter-agent range d_ij (eq. 3): i's predicted position projected onto the circle of
      radius d_ij around j's predicted position, heading unchanged, weight 1.
    The new pose is their weighted mean (`average_hypotheses`). Nothing is optimised and nothing
    smoothed: the past is never revised and the start priors are forgotten after the first
    averages (ranges leave the fleet's rigid motion free, so it random-walks with the range
    noise), which is what the MAP estimator adds. Each hypothesis must pass a chi-square gate
    against the prediction (`eval.baselines.gate_prob`, as the EKF baselines): without it one
    aliased front-end pose (about one in five, `gpc_server/frontend/pipeline.py`) throws an
    agent metres away, and MAP's own gate and PCM would win by robustness alone.

    Covariances (world frame): prediction, the EKF form F P F^T + G Q G^T; a relative-pose
    hypothesis, the same with the relative pose's covariance in place of Q; a range hypothesis,
    j's position covariance plus sigma_r^2 along the line of sight, plus i's own position
    covariance across it (the projection keeps i's tangential error), heading from i. The
    averaged covariance is sum_k w_k P_k, an upper bound for any correlation (see
    `average_hypotheses`). Agents with an unknown start pose are dead-reckoned in their own
    frame, as in the baselines.
    """

    def __init__(self, meta: RunMeta, cfg: GPCConfig, *, frontend: Any) -> None:
        super().__init__(meta, cfg)
        self._frontend = frontend
        # as in method gpc: the front-end sees every packet (its match verification needs the
        # odometry and ranges) and knows which agents share a frame (known starts: "world")
        frontend.frame_of = lambda a: self.tracks[a].frame
        self._history: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {}

    def _on_agent(self, spec: AgentSpec) -> None:
        self._frontend.add_agent(spec)

    def ingest(self, packet: MeasurementPacket) -> None:
        if packet.agent_id in self.tracks:
            self._frontend.record(packet)
        super().ingest(packet)

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        for a, pk in packets.items():
            t = self.tracks[a]
            if pk.odometry is not None:
                delta, q = odometry_increment(pk.odometry, t.spec.odometry_noise)
                t.xyt, t.cov_world = predict_pose(t.xyt, t.cov_world, delta, q)
        hyps: dict[str, list[tuple[np.ndarray, np.ndarray, float]]] = {}
        for a, pk in packets.items():
            if pk.scan is not None:
                spec = self.tracks[a].spec
                for m in self._frontend.observe(a, stamp_s, pk.scan, spec):
                    self._pose_hypothesis(m, hyps)
            for r in pk.ranges:
                self._range_hypothesis(
                    a, r.to_agent, r.range_m, self.range_sigma_m(pk, r.sigma_m), hyps
                )
        for a, found in hyps.items():
            t = self.tracks[a]
            xs, ps, ws = zip(*[(t.xyt, t.cov_world, 1.0), *found], strict=True)
            t.xyt, t.cov_world = average_hypotheses(list(xs), list(ps), list(ws))
        for a in packets:
            t = self.tracks[a]
            self._history.setdefault(a, {})[to_stamp_us(stamp_s)] = (t.xyt.copy(), t.cov_world)
            self._record(a, stamp_s)

    def _gate(self, dof: int) -> float:
        return gate_threshold(dof, self.params.gate_prob)

    def _cooperates(self, a: str, b: str) -> bool:
        ta, tb = self.tracks.get(a), self.tracks.get(b)
        return ta is not None and tb is not None and ta.known_start and tb.known_start

    def _pose_hypothesis(
        self,
        m: RelativePoseMeasurement,
        hyps: dict[str, list[tuple[np.ndarray, np.ndarray, float]]],
    ) -> None:
        past = self._history.get(m.agent_a, {}).get(to_stamp_us(m.stamp_a_s))
        if past is None or not self._cooperates(m.agent_a, m.agent_b):
            self.count("relative_poses_unused")
            return
        xyt, cov = predict_pose(past[0], past[1], np.asarray(m.T_a_b_xyt), np.asarray(m.cov_xyt))
        now = self.tracks[m.agent_b]
        r = np.array([*(xyt[:2] - now.xyt[:2]), se2.wrap_angle(xyt[2] - now.xyt[2])])
        if float(r @ np.linalg.solve(now.cov_world + cov, r)) > self._gate(3):
            self.count("relative_poses_gated")
            return
        hyps.setdefault(m.agent_b, []).append((xyt, cov, float(m.confidence)))
        self.count("relative_poses_averaged")

    def _range_hypothesis(
        self,
        a: str,
        b: str,
        range_m: float,
        sigma_m: float,
        hyps: dict[str, list[tuple[np.ndarray, np.ndarray, float]]],
    ) -> None:
        if not self._cooperates(a, b):
            return
        ta, tb = self.tracks[a], self.tracks[b]
        diff = ta.xyt[:2] - tb.xyt[:2]
        d = float(np.hypot(*diff))
        if d < 1e-6:
            self.count("ranges_degenerate")
            return
        u = diff / d
        s2 = float(u @ (ta.cov_world[:2, :2] + tb.cov_world[:2, :2]) @ u) + sigma_m**2
        if (range_m - d) ** 2 / s2 > self._gate(1):
            self.count("ranges_gated")
            return
        across = np.eye(2) - np.outer(u, u)
        cov = np.zeros((3, 3))
        cov[:2, :2] = tb.cov_world[:2, :2] + sigma_m**2 * np.outer(u, u)
        cov[:2, :2] += across @ ta.cov_world[:2, :2] @ across
        cov[2, 2] = ta.cov_world[2, 2]
        xyt = np.array([*(tb.xyt[:2] + range_m * u), ta.xyt[2]])
        hyps.setdefault(a, []).append((xyt, cov, 1.0))
        self.count("ranges_averaged")
