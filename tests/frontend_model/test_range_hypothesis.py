"""Range-only hypotheses of an agent pair's frame transform (gpc_server/frontend/
range_hypothesis.py): recovered where the paths fix it, refused where they do not, and the sigma
where the agents ranged does not grow with the distance from b's frame origin."""

from __future__ import annotations

import numpy as np
import pytest
from two_agent_evidence import Motion, two_agent_evidence, unicycle_truth

from gpc_server import se2
from gpc_server.frontend.range_hypothesis import fit_range_hypothesis
from gpc_server.frontend.settings import HypothesisSettings
from gpc_server.frontend.verification import FleetEvidence
from graph.gating import point_sigma_m

TURNING: Motion = {"a": ((0.0, 0.0, 0.0), 0.5, 0.1), "b": ((6.0, 2.0, 1.0), 0.4, -0.15)}
# two agents side by side on parallel straight lines: the ranges are all the same number
PARALLEL: Motion = {"a": ((0.0, 0.0, 0.0), 0.5, 0.0), "b": ((0.0, 5.0, 0.0), 0.5, 0.0)}


def _evidence(motion: Motion, steps: int, *, noise_m: float = 0.0, seed: int = 0) -> FleetEvidence:
    truth = unicycle_truth(motion, steps)
    return two_agent_evidence(motion, truth, range_noise_m=noise_m, range_sigma_m=0.1, seed=seed)


def _true_H(motion: dict) -> np.ndarray:
    return se2.between(np.array(motion["a"][0]), np.array(motion["b"][0]))


@pytest.mark.parametrize("noise_m", [0.0, 0.1])
def test_turning_paths_give_the_true_transform(noise_m):
    ev = _evidence(TURNING, 300, noise_m=noise_m)
    h = fit_range_hypothesis(ev, "a", "b", 30.0)
    assert h is not None and h.ranges >= 12
    p_b = ev.pose("b", 30.0)  # where b was: the hypothesis must put it where it truly was
    gap = se2.compose(h.H_a_b, p_b)[:2] - se2.compose(_true_H(TURNING), p_b)[:2]
    assert float(np.hypot(*gap)) < 0.1 + 3 * noise_m
    dyaw = abs(float(se2.wrap_angle(h.H_a_b[2] - _true_H(TURNING)[2])))
    assert dyaw < np.radians(2 + 20 * noise_m)
    assert h.sigma_m <= HypothesisSettings().max_sigma_m


def test_too_few_ranges_give_no_hypothesis():
    ev = _evidence(TURNING, 300)
    assert fit_range_hypothesis(ev, "a", "b", 30.0, HypothesisSettings(min_ranges=1000)) is None
    assert fit_range_hypothesis(ev, "a", "b", -100.0) is None  # none in the window


def test_parallel_straight_paths_leave_the_transform_open():
    ev = _evidence(PARALLEL, 300, noise_m=0.05)
    assert fit_range_hypothesis(ev, "a", "b", 30.0) is None


def test_point_sigma_is_heading_times_lever_at_the_point():
    sigma_rad = 0.1
    cov = np.diag([0.0, 0.0, sigma_rad**2])
    for p in (np.array([0.0, 0.0]), np.array([30.0, 0.0]), np.array([-3.0, 4.0])):
        assert point_sigma_m(cov, p) == pytest.approx(sigma_rad * np.hypot(*p), abs=1e-12)
    assert point_sigma_m(np.diag([0.04, 0.01, 0.0]), np.array([50.0, 50.0])) == pytest.approx(0.2)
