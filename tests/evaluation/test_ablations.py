"""The GPC ablations of Tables 3-4: registered, and GPC-NoMAP's averaging is what its docstring
says (a convex combination whose covariance bound holds for any correlation, gated)."""

from __future__ import annotations

import numpy as np
import pytest

from gpc_server import se2
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.evaluation.experiments import ABLATIONS
from gpc_server.methods import METHODS, run_method
from gpc_server.methods.ablations import NoMapAveraging, average_hypotheses
from gpc_server.metrics import evaluate
from gpc_server.sim import simulate
from graph.types import RelativePoseMeasurement


def test_every_ablation_of_table3_is_registered() -> None:
    assert set(ABLATIONS) <= set(METHODS)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_average_covariance_bounds_the_error_of_correlated_hypotheses(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(3, 3))
    joint = a @ a.T + np.eye(3)  # two hypotheses whose errors are correlated
    L = np.linalg.cholesky(np.kron(np.array([[1.0, 0.8], [0.8, 1.0]]), joint) * 0.01)
    truth = np.array([1.0, -2.0, 0.3])
    w = [1.0, rng.uniform(0.2, 1.0)]
    errs = []
    for _ in range(4000):
        e = (L @ rng.normal(size=6)).reshape(2, 3)
        mean, cov = average_hypotheses([truth + e[0], truth + e[1]], [joint * 0.01] * 2, w)
        errs.append(mean - truth)
    empirical = np.cov(np.array(errs).T)
    assert np.linalg.eigvalsh(cov - empirical).min() > -2e-4  # bound, up to sampling noise


def test_average_heading_wraps_at_pi() -> None:
    mean, _ = average_hypotheses(
        [np.array([0.0, 0.0, np.pi - 0.1]), np.array([0.0, 0.0, -np.pi + 0.1])],
        [np.eye(3)] * 2,
        [1.0, 1.0],
    )
    assert abs(se2.wrap_angle(mean[2] - np.pi)) < 1e-9


class _OneRelativePose:
    """A front-end that emits one relative pose at the first keyframe of agent a1."""

    def __init__(self, T_a_b: np.ndarray) -> None:
        self.T, self.sent = T_a_b, False

    def add_agent(self, spec) -> None:
        pass

    def record(self, packet) -> None:
        pass

    def observe(self, agent_id, stamp_s, scan, spec):
        if agent_id != "a1" or self.sent or stamp_s < 1.0:
            return []
        self.sent = True
        return [
            RelativePoseMeasurement(
                agent_a="a0",
                agent_b="a1",
                stamp_a_s=0.0,
                stamp_b_s=stamp_s,
                T_a_b_xyt=self.T,
                cov_xyt=np.diag([0.01, 0.01, 1e-4]),
                confidence=0.9,
                provenance="test",
            )
        ]


def _run_with(T_of_run) -> tuple[NoMapAveraging, dict]:
    run = simulate(SimConfig(agents=2, steps=30, seed=3, threads=1, comm_range_m=0.1))
    truth = run.truth_trajectories()
    est = NoMapAveraging(run.header.meta, GPCConfig(), frontend=_OneRelativePose(T_of_run(truth)))
    for spec in run.header.agents:
        est.add_agent(spec)
    for p in run.packets:
        est.ingest(p)
    return est, evaluate(est.trajectories(), truth, alignment="fleet").__dict__


def _true_T(truth) -> np.ndarray:
    a, b = truth["a0"], truth["a1"]
    i = int(np.argmin(np.abs(b.stamps_s - 1.0)))
    return se2.compose(se2.inverse(a.xyt[0]), b.xyt[i])


def test_a_true_relative_pose_is_averaged_and_a_false_one_gated() -> None:
    est, _ = _run_with(_true_T)
    assert est.counts.get("relative_poses_averaged") == 1
    est, _ = _run_with(lambda truth: _true_T(truth) + np.array([5.0, -4.0, 1.0]))
    assert est.counts.get("relative_poses_gated") == 1
    assert "relative_poses_averaged" not in est.counts


def test_no_map_on_ranges_runs_and_is_not_overconfident() -> None:
    run = simulate(SimConfig(agents=3, steps=40, seed=2, threads=1, sensor="radio"))
    res = run_method("gpc-no-map", run, GPCConfig())
    m = evaluate(res.estimates, run.truth_trajectories(), alignment="fleet")
    assert res.stats["counts"].get("ranges_averaged", 0) > 0
    assert m.nees.nees_mean is not None and m.nees.nees_mean < 7.815


def test_gestalt_sweep_sets_alpha_in_the_shipped_weights() -> None:
    """Fig. 3 varies alpha at inference: the trained alpha of gpc.pt must not override it."""
    from frontend_model.train import load_default_model
    from gpc_server.methods.ablations import fixed_gestalt_weights

    alpha = (0.0, 1.0, 0.2, 0.2, 0.2)
    cfg = GPCConfig(model={"alpha_init": alpha})
    run = simulate(cfg.sim.model_copy(update={"agents": 1, "steps": 2, "threads": 1}))
    est = fixed_gestalt_weights(run.header.meta, cfg)
    got = est.frontend.calibrator.model.gestalt.alpha.detach().numpy()
    np.testing.assert_allclose(got, alpha, atol=1e-5)
    shipped = load_default_model().gestalt.alpha.detach().numpy()
    assert np.abs(shipped - np.array(alpha)).max() > 0.05  # the override changed something
