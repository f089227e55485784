"""Every factor kind the FleetGraph commits has a plain form (graph/factor_specs.py,
graph/graph_state.py): captured as rows (gtsam's own factors) or as its builder's spec (the
CustomFactors of RSSI, landmark ranges, range-bearings), then rebuilt, it has the same error and
Jacobians, bit for bit, at seeded values; a graph with every kind rebases and a graph rebuilt
from its state and journal is the live one bit for bit; a factor built outside a registered
builder stops the rebases and the graph says why."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gtsam
import numpy as np
import pytest

from graph import factor_specs, factors, graph_state
from graph.config import GraphConfig
from graph.fleet_graph import FleetGraph

COV = np.diag([1e-3, 1e-3, 1e-4])
LM = np.array([3.0, -1.5])

KINDS: dict[str, Callable[[], gtsam.NonlinearFactor]] = {
    "prior": lambda: factors.prior_factor(
        1, np.array([0.2, -0.1, 0.3]), sigma_xy_m=0.1, sigma_theta_rad=0.05
    ),
    "odometry": lambda: factors.odometry_factor(1, 2, np.array([0.5, 0.1, 0.2]), COV),
    "range": lambda: factors.range_factor(1, 2, 2.5, sigma_m=0.1),
    "absolute_pose": lambda: factors.absolute_pose_factor(1, np.array([1.0, 2.0, 0.5]), COV),
    "rssi": lambda: factors.rssi_factor(
        1, LM, -55.0, sigma_db=4.0, tx_power_dbm=-40.0, path_loss_exponent=2.2, wall_loss_db=3.4
    ),
    "rssi_scan": lambda: factors.rssi_scan_factor(
        1,
        np.array([LM, LM + 2.0]),
        np.array([-55.0, -61.0]),
        sigma_db=4.0,
        tx_power_dbm=-40.0,
        path_loss_exponent=2.2,
        wall_loss_db=np.array([0.0, 3.4]),
    ),
    "rssi_scan_unheard": lambda: factors.rssi_scan_factor(
        1,
        np.array([LM]),
        np.array([-55.0]),
        sigma_db=4.0,
        tx_power_dbm=-40.0,
        path_loss_exponent=2.2,
        wall_loss_db=np.array([0.0]),
        floor_dbm=-70.0,
        unheard_xy_m=np.array([LM + 40.0]),
        unheard_wall_loss_db=np.array([6.8]),
    ),
    "landmark_range": lambda: factors.landmark_range_factor(1, LM, 3.2, sigma_m=0.2),
    "landmark_range_bearing": lambda: factors.landmark_range_bearing_factor(
        1,
        LM,
        3.2,
        0.4,
        sigma_range_m=0.1,
        sigma_bearing_rad=0.05,
        kernel="huber",
        width=1.3,
    ),
    # gtsam's own BearingRangeFactorPose2: its row keeps the graph's kernel width, 1.0 here
    "range_bearing": lambda: factors.range_bearing_factor(
        1, 2, 2.1, -0.7, sigma_range_m=0.1, sigma_bearing_rad=0.05, kernel="cauchy", width=1.0
    ),
    "range_bearing_gaussian": lambda: factors.range_bearing_factor(
        1, 2, 2.1, -0.7, sigma_range_m=0.1, sigma_bearing_rad=0.05
    ),
}


def _values(seed: int) -> gtsam.Values:
    rng = np.random.default_rng(seed)
    values = gtsam.Values()
    for key in (1, 2):
        x, y, t = rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-np.pi, np.pi)
        values.insert(j=key, pose2=gtsam.Pose2(x, y, t))
    return values


def _roundtrip(factor: gtsam.NonlinearFactor) -> gtsam.NonlinearFactor:
    ints, floats, spec = graph_state.factor_row(factor, 1.0)
    if spec is not None:  # as a snapshot stores it: arrays copied, kwargs a dict
        name, args, kwargs = spec
        spec = (name, tuple(np.array(a) if isinstance(a, np.ndarray) else a for a in args), kwargs)
    rebuilt = graph_state.factor_from_row(np.array(ints), np.array(floats), spec)
    assert rebuilt is not None and rebuilt is not factor
    return rebuilt


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_capture_then_rebuild_gives_the_same_error_and_jacobians(kind: str) -> None:
    factor = KINDS[kind]()
    rebuilt = _roundtrip(factor)
    assert type(rebuilt) is type(factor)
    assert list(rebuilt.keys()) == list(factor.keys())
    for seed in range(5):
        values = _values(seed)
        assert rebuilt.error(values) == factor.error(values)
        a_want, b_want = factor.linearize(values).jacobian()
        a_got, b_got = rebuilt.linearize(values).jacobian()
        np.testing.assert_array_equal(a_got, a_want)
        np.testing.assert_array_equal(b_got, b_want)
        if isinstance(factor, gtsam.CustomFactor):  # whitened error, before the kernel
            np.testing.assert_array_equal(
                rebuilt.unwhitenedError(values), factor.unwhitenedError(values)
            )
    # the error actually depends on the values (the comparison above is not trivial)
    assert factor.error(_values(0)) != factor.error(_values(1))


def test_a_spec_copies_array_arguments() -> None:
    lm = LM.copy()
    factor = factors.landmark_range_factor(1, lm, 3.2, sigma_m=0.2)
    lm[:] = 100.0  # the caller reuses its buffer
    _, args, _ = factor_specs.spec_of(factor)
    np.testing.assert_array_equal(args[1], LM)
    values = _values(3)
    assert _roundtrip(factor).error(values) == factor.error(values)


def test_a_closure_without_a_spec_or_with_a_non_plain_argument_is_refused() -> None:
    raw = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [1], lambda this, v, j: np.zeros(1))
    with pytest.raises(graph_state.GraphStateError, match="outside a @plain_factor builder"):
        graph_state.factor_row(raw, 1.0)

    @factor_specs.plain_factor
    def odd(key: int, thing: Any) -> gtsam.CustomFactor:
        return gtsam.CustomFactor(
            gtsam.noiseModel.Unit.Create(1), [key], lambda this, v, j: np.zeros(1)
        )

    with pytest.raises(graph_state.GraphStateError, match="argument of type object"):
        graph_state.factor_row(odd(1, object()), 1.0)
    with pytest.raises(graph_state.GraphStateError, match="no @plain_factor builder named"):
        graph_state.factor_from_row(
            np.array([graph_state._CUSTOM, 1, 0, 0, 0, 0]),
            np.zeros(graph_state.FLOAT_COLS),
            ("graph.factors.no_such_factor", (1,), {}),
        )


def _every_kind_graph(every: int | None = 5) -> FleetGraph:
    """Two anchored agents (one with a start covariance: an absolute-pose prior) and one in its
    own frame that merges by landmark range-bearings; every map and inter-agent factor kind,
    RSSI scans with an unheard beacon among them."""
    g = FleetGraph(GraphConfig(rebase_every_factors=every))
    g.add_agent("a", np.zeros(3))
    g.add_agent("b", np.array([0.0, 2.0, 0.0]), start_cov_xyt=COV)
    g.add_agent("c")
    landmarks = [np.array([4.0, 1.0]), np.array([-1.0, 3.0]), np.array([2.0, -2.0])]
    rng = np.random.default_rng(7)
    truth = {"a": gtsam.Pose2(), "b": gtsam.Pose2(0.0, 2.0, 0.0), "c": gtsam.Pose2(1.0, -1, 0.3)}
    step = np.array([0.1, 0.0, 0.03])
    for k in range(1, 61):
        t = 0.1 * k
        for a in truth:
            truth[a] = truth[a].compose(gtsam.Pose2(*step))
            g.add_odometry(a, t, step + rng.normal(0, 1e-3, 3), COV)
        lm = landmarks[k % 3]
        if k % 4 == 0:
            g.add_rssi(
                "a",
                t,
                lm,
                -40.0 - 22.0 * np.log10(np.hypot(*(truth["a"].translation() - lm))),
                sigma_db=4.0,
                tx_power_dbm=-40.0,
                path_loss_exponent=2.2,
            )
            g.add_landmark_range(
                "b", t, lm, float(np.hypot(*(truth["b"].translation() - lm))), sigma_m=0.1
            )
        if k % 4 == 2:  # one scan: two beacons heard, one far one not (a censored reading)
            heard = np.array(landmarks[:2])
            d = np.hypot(*(heard - truth["a"].translation()).T)
            g.add_rssi_scan(
                "a",
                t,
                heard,
                -40.0 - 22.0 * np.log10(d),
                sigma_db=4.0,
                tx_power_dbm=-40.0,
                path_loss_exponent=2.2,
                wall_loss_db=np.zeros(2),
                floor_dbm=-75.0,
                unheard_xy_m=np.array([[60.0, 40.0]]),
                unheard_wall_loss_db=np.array([3.4]),
            )
        if k % 3 == 0:
            for a in ("a", "c"):
                d = truth[a].transformTo(lm)
                g.add_landmark_range_bearing(
                    a,
                    t,
                    lm,
                    float(np.hypot(*d)),
                    float(np.arctan2(d[1], d[0])),
                    sigma_range_m=0.05,
                    sigma_bearing_rad=0.02,
                )
        if k % 5 == 0:
            d = truth["a"].transformTo(truth["b"].translation())
            g.add_range_bearing(
                "a",
                "b",
                t,
                float(np.hypot(*d)),
                float(np.arctan2(d[1], d[0])),
                sigma_range_m=0.05,
                sigma_bearing_rad=0.02,
            )
            g.add_range("a", "b", t, float(np.hypot(*d)), sigma_m=0.1)
        g.update()
        if k == 30:
            g.latest_estimates()
    return g


def test_a_graph_with_every_factor_kind_rebases_and_rebuilds_bit_for_bit() -> None:
    g = _every_kind_graph()
    counts = g.counts()
    for kind in (
        "rssi",
        "rssi_unheard",
        "landmark_ranges",
        "landmark_range_bearing",
        "range_bearing",
    ):
        assert counts.get(kind, 0) > 0, (kind, counts)
    assert g.merge_info("c").state == "merged"
    status = g.rebase_status()
    assert status["rebases"] and status["rebase_blocked"] is None, status
    base = g.base_state()
    assert base is not None
    names = {c[2] for c in base["custom"]}
    assert names == {
        "graph.factors.rssi_factor",
        "graph.factors.rssi_scan_factor",
        "graph.factors.landmark_range_factor",
        "graph.factors.landmark_range_bearing_factor",
    }  # range_bearing_factor is gtsam's BearingRangeFactorPose2: a plain row, no spec
    assert len(g.journal()) < 40  # the tail since the last rebase, not every call
    rebuilt = FleetGraph.from_state(base, g.journal(), g.config)
    got, want = rebuilt.latest_estimates(), g.latest_estimates()
    for a in want:
        np.testing.assert_array_equal(got[a].xyt, want[a].xyt)
        np.testing.assert_array_equal(got[a].cov_xyt, want[a].cov_xyt)
        np.testing.assert_array_equal(rebuilt.trajectory(a).xyt, g.trajectory(a).xyt)
    assert rebuilt.counts() == g.counts()
    assert rebuilt.rejections == g.rejections
    assert rebuilt.rebase_status() == g.rebase_status()


def test_a_factor_without_a_plain_form_stops_the_rebases_and_says_why(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # an RSSI builder that is not registered (a plugin's closure, say)
    monkeypatch.setattr(factors, "rssi_factor", factors.rssi_factor.__wrapped__)  # type: ignore[attr-defined]
    g = FleetGraph(GraphConfig(rebase_every_factors=4))
    g.add_agent("a", np.zeros(3))
    for k in range(1, 60):
        g.add_odometry("a", 0.1 * k, np.array([0.1, 0.0, 0.02]), COV)
        if k == 30:
            assert g.rebase_status()["base_records"] > 0
            g.add_rssi(
                "a", 0.1 * k, LM, -50.0, sigma_db=4.0, tx_power_dbm=-40.0, path_loss_exponent=2.0
            )
        g.update()
    status = g.rebase_status()
    assert not status["rebases"]
    assert "CustomFactor built outside a @plain_factor builder" in status["rebase_blocked"]
    base = g.base_state()
    assert base is not None and [e for e in g.journal() if e[0] == "add_rssi"]
    rebuilt = FleetGraph.from_state(base, g.journal(), g.config)
    np.testing.assert_array_equal(rebuilt.trajectory("a").xyt, g.trajectory("a").xyt)
    assert rebuilt.rebase_status() == status


def test_an_older_states_range_bearing_spec_rebuilds_as_gtsams_factor() -> None:
    """Until session 20 an inter-agent range-bearing was a CustomFactor, stored as its spec
    (state version 2). Such a spec still rebuilds, through the same builder, as the
    `BearingRangeFactorPose2` that replaced it, with the same error."""
    args, kwargs = (1, 2, 2.1, -0.7), {"sigma_range_m": 0.1, "sigma_bearing_rad": 0.05}
    spec = ("graph.factors.range_bearing_factor", args, kwargs)
    ints = np.array([graph_state._CUSTOM, 1, 2, 0, 0, 0])
    rebuilt = graph_state.factor_from_row(ints, np.zeros(graph_state.FLOAT_COLS), spec)
    assert isinstance(rebuilt, gtsam.BearingRangeFactorPose2)
    want = factors.range_bearing_factor(*args, **kwargs)
    for seed in range(3):
        assert rebuilt.error(_values(seed)) == want.error(_values(seed))
