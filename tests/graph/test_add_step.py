"""`FleetGraph.add_step` (a stamp of a fleet in one compiled call) against the per-packet calls.

The step is defined as `add_odometry` for each row, then `add_range` for each range: so on
seeded inputs the two must give the same graph bit for bit (estimates, covariances, counts,
histories, plain-data state), and a refused step must change nothing.
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np
import pytest
from graph_scenarios import make_scenario, square_controls

from api.errors import InputError
from graph.config import GraphConfig
from graph.fleet_graph import FleetGraph
from graph.graph_state import export_state
from graph.types import RelativePoseMeasurement, StepPackets

COV = np.diag([0.02, 0.02, 0.01]) ** 2
STARTS = {
    "a": np.array([0.0, 0.0, 0.0]),
    "b": np.array([4.0, 1.0, 0.5]),
    "c": np.array([-3.0, 2.0, -1.0]),
    "d": np.array([1.0, -4.0, 2.0]),
}


_PAIRS = (("a", "b"), ("b", "a"), ("a", "c"), ("c", "d"), ("b", "d"))


def _inputs(
    seed: int, steps: int, agents: str = "abcd", pairs_at: Callable[[int], tuple] = lambda t: _PAIRS
) -> list[tuple[float, list, list]]:
    """Per stamp: (stamp_s, [(agent, delta, cov)], [(agent, other, range_m, sigma)]), noisy;
    the ranges of stamp t between `pairs_at(t)`."""
    rng = np.random.default_rng(seed)
    starts = {a: STARTS[a] for a in agents}
    controls = {a: square_controls(side_m=1.0 + i, laps=2) for i, a in enumerate(starts)}
    scenario = make_scenario(starts, controls)
    out = []
    for t in range(1, steps + 1):
        odometry = []
        for a in starts:
            delta = gtsam.Pose2(*scenario.deltas[a][t - 1]).compose(
                gtsam.Pose2.Expmap(rng.multivariate_normal(np.zeros(3), COV))
            )
            odometry.append((a, np.array([delta.x(), delta.y(), delta.theta()]), COV.copy()))
        ranges = []
        for a, b in pairs_at(t):
            true_m = np.hypot(*(scenario.truth[a][t, :2] - scenario.truth[b][t, :2]))
            ranges.append((a, b, float(true_m + rng.normal(0.0, 0.05)), 0.05))
        out.append((float(scenario.stamps_s[t]), odometry, ranges))
    return out


def _graph(cfg: GraphConfig) -> FleetGraph:
    graph = FleetGraph(cfg)
    graph.add_agent("a", STARTS["a"])
    graph.add_agent("b", STARTS["b"])
    graph.add_agent("c")  # unknown frames: ranges are buffered until they merge
    graph.add_agent("d")
    graph.update()
    return graph


def _feed(graph: FleetGraph, inputs: list, *, step: bool) -> list[str]:
    outcomes: list[str] = []
    for stamp_s, odometry, ranges in inputs:
        if step:
            outcomes += graph.add_step(graph.step_packets(stamp_s, odometry, ranges))
        else:
            for a, d, q in odometry:
                graph.add_odometry(a, stamp_s, d, q)
            outcomes += [graph.add_range(a, b, stamp_s, r, s) for a, b, r, s in ranges]
        graph.update()
    return outcomes


def _same_state(g1: FleetGraph, g2: FleetGraph) -> None:
    s1, s2 = export_state(g1), export_state(g2)
    assert s1.keys() == s2.keys()
    for key in s1:
        a, b = s1[key], s2[key]
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), key
        elif key == "agents":
            for row1, row2 in zip(a, b, strict=True):
                for x, y in zip(row1, row2, strict=True):
                    assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y, key
        elif key == "counts":  # the same counts, first counted in another order
            assert dict(a) == dict(b)
        else:
            assert a == b, key


def _same_estimates(g1: FleetGraph, g2: FleetGraph) -> None:
    e1, e2 = g1.latest_estimates(), g2.latest_estimates()
    assert e1.keys() == e2.keys()
    for a in e1:
        assert np.array_equal(e1[a].xyt, e2[a].xyt) and np.array_equal(e1[a].cov_xyt, e2[a].cov_xyt)
        assert e1[a].stamp_s == e2[a].stamp_s and e1[a].frame == e2[a].frame
        t1, t2 = g1.trajectory(a), g2.trajectory(a)
        assert np.array_equal(t1.xyt, t2.xyt) and np.array_equal(t1.stamps_s, t2.stamps_s)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_step_is_its_packets_in_order_bit_for_bit(seed: int) -> None:
    cfg = GraphConfig(odometry_history_s=5.0)  # 50 packets: rows fill and drop old entries
    inputs = _inputs(seed, 120)
    by_packet, by_step = _graph(cfg), _graph(cfg)
    out_packet = _feed(by_packet, inputs, step=False)
    out_step = _feed(by_step, inputs, step=True)
    assert out_step == out_packet
    assert {"thinned", "committed", "buffered"} <= set(out_step)
    assert by_step.counts() == by_packet.counts() and by_step.counts()["merges"] >= 1
    _same_estimates(by_step, by_packet)
    _same_state(by_step, by_packet)
    # a late relative pose attaches through the same history entry in both
    for graph in (by_step, by_packet):
        m = RelativePoseMeasurement(
            "a", "b", 11.05, 11.95, np.array([1.0, 0.5, 0.1]), COV, provenance="test"
        )
        graph.add_relative_pose(m)
    _same_estimates(by_step, by_packet)


def test_a_merge_inside_a_stamp_changes_the_range_thinning_from_the_next_stamp_on() -> None:
    """a and b know their start, c does not; every stamp from the second has a b-c range, then
    an a-c range.
    Across frames the graph keeps ranges 0.1 s apart, within one frame 0.5 s. The stamp's b-c
    range merges c, and the a-c range after it is still kept, on both paths: `add_step` thins
    a whole stamp before any range of it can merge, so the intervals follow the new frames from
    the next stamp on. Before that rule, the per-packet path thinned it and the two paths
    differed in 53 range outcomes (338 against 312 factors)."""
    inputs = _inputs(0, 159, "abc", lambda t: (("b", "c"), ("a", "c")) if t > 1 else (("a", "c"),))
    graphs = []
    for step in (False, True):
        graph = FleetGraph(GraphConfig())
        graph.add_agent("a", STARTS["a"])
        graph.add_agent("b", STARTS["b"])
        graph.add_agent("c")
        graph.update()
        graphs.append((graph, _feed(graph, inputs, step=step)))
    (by_packet, out_packet), (by_step, out_step) = graphs
    assert out_step == out_packet
    merged_at = out_step.index("committed")  # the b-c range that merged c
    assert merged_at % 2 == 1 and out_step[merged_at + 1] == "committed"  # a-c, same stamp
    assert out_step[merged_at + 2 : merged_at + 6] == ["thinned"] * 4  # in one frame: 0.5 s
    assert by_step.counts() == by_packet.counts() and by_step.counts()["merges"] == 1
    _same_estimates(by_step, by_packet)
    _same_state(by_step, by_packet)


def test_a_stepped_graph_replays_from_its_journal_and_restores_from_its_state() -> None:
    cfg = GraphConfig(rebase_every_factors=None)  # the journal from the first call on
    graph = _graph(cfg)
    _feed(graph, _inputs(3, 60), step=True)
    assert any(entry[0] == "add_step" for entry in graph.journal())
    _same_estimates(FleetGraph.from_journal(graph.journal(), cfg), graph)
    assert graph.rebase()  # the state as plain data, and iSAM2 rebuilt from it
    later = _inputs(4, 80)[60:]
    _feed(graph, later[:10], step=True)
    state = graph.base_state()
    assert state is not None
    restored = FleetGraph.from_state(state, graph.journal(), config=cfg)
    _same_estimates(restored, graph)
    _same_state(restored, graph)
    _feed(graph, later[10:], step=True)  # both go on alike
    _feed(restored, later[10:], step=True)
    _same_estimates(restored, graph)


def test_a_history_longer_than_its_first_rows_grows_and_keeps_every_entry() -> None:
    """No keyframe for 300 stamps: the rows double (64 -> 512) and hold every in-horizon stamp."""
    cfg = GraphConfig(keyframe_distance_m=1e9, keyframe_angle_rad=1e9, odometry_history_s=60.0)
    graph = FleetGraph(cfg)
    graph.add_agent("a", np.zeros(3))
    for k in range(1, 301):
        graph.add_step(graph.step_packets(0.1 * k, [("a", np.array([0.01, 0, 0]), COV)]))
    stamps_us, keyframes, increments = graph._state.history(0)  # noqa: SLF001
    assert len(stamps_us) == 301 and stamps_us[-1] == 30_000_000 and not keyframes.any()
    assert np.allclose(increments[:, 0], 0.01 * np.arange(301))
    assert graph._state.history_capacity == 512  # noqa: SLF001


def _refused(graph: FleetGraph, packets: StepPackets, match: str) -> None:
    before = export_state(graph)
    journal = len(graph.journal())
    with pytest.raises(InputError, match=match):
        graph.add_step(packets)
    after = export_state(graph)
    for key in ("agents", "last_range_us", "counts"):
        assert str(after[key]) == str(before[key]), key
    assert graph.journal()[journal][-1] == "raised"


def test_a_refused_step_says_why_and_changes_nothing() -> None:
    graph = _graph(GraphConfig())
    inputs = _inputs(5, 3)
    stamp_s, odometry, ranges = inputs[0]
    graph.add_step(graph.step_packets(stamp_s, odometry, ranges))
    graph.update()
    stamp_s, odometry, ranges = inputs[1]
    _refused(
        graph,
        graph.step_packets(stamp_s, [odometry[0], odometry[0]]),
        "two odometry rows of 'a'",
    )
    _refused(
        graph,
        graph.step_packets(inputs[0][0], odometry),  # the stamp already had its packets
        "not after its previous stamp",
    )
    _refused(
        graph,
        graph.step_packets(stamp_s, odometry[:1], [("a", "a", 1.0, 0.1)]),
        "to itself",
    )
    _refused(
        graph,
        graph.step_packets(stamp_s, odometry[:1], [("a", "b", 1.0, 0.1)]),  # b not at the stamp
        "need odometry up to that stamp",
    )
    bad = graph.step_packets(stamp_s, odometry[:1])
    _refused(
        graph,
        StepPackets(stamp_s, bad.odometry, np.array([7]), bad.range_m, bad.range_sigma_m),
        "agent index 7",
    )
    # the refusals left the graph as it was: the same step now gives a packet graph's results
    twin = _graph(GraphConfig())
    _feed(twin, inputs[:2], step=False)
    graph.add_step(graph.step_packets(stamp_s, odometry, ranges))
    graph.update()
    _same_estimates(graph, twin)


def test_step_packets_refuse_what_the_kernel_cannot_read() -> None:
    graph = _graph(GraphConfig())
    with pytest.raises(ValueError, match=r"\(k, 12\)"):
        StepPackets(0.1, np.zeros((2, 11)), np.zeros(2, int), np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="agents must be"):
        StepPackets(0.1, np.zeros((2, 12)), np.zeros(3, int), np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="finite"):
        StepPackets(0.1, np.full((1, 12), np.nan), np.zeros(1, int), np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="positive"):
        StepPackets(0.1, np.zeros((0, 12)), np.zeros(2, int), np.ones(1), np.zeros(1))
    with pytest.raises(ValueError, match="3x3"):
        graph.step_packets(0.1, [("a", np.zeros(3), np.eye(2))])
    with pytest.raises(Exception, match="unknown agent 'z'"):
        graph.step_packets(0.1, [("z", np.zeros(3), COV)])
    packets = graph.step_packets(0.1, [("a", [0.1, 0.0, 0.0], COV.tolist())])
    assert not packets.odometry.flags.writeable  # the kernel reads them unchecked
    assert packets.delta_xyt.tolist() == [[0.1, 0.0, 0.0]]
    assert np.array_equal(packets.cov_xyt[0], COV)
