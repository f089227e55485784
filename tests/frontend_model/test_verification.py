"""Verification of cross-frame matches before a merge (gpc_server/frontend/verification.py):
planted false hypotheses that agree with each other (a repeated room one room over) are refused
by the ranges, true ones pass, and a fleet without ranges needs more support and no rival."""

from __future__ import annotations

import numpy as np
import pytest
from two_agent_evidence import DT_S, Motion, two_agent_evidence, unicycle_truth

from gpc_server import se2
from gpc_server.frontend.verification import FleetEvidence, PairEvidence, verify
from graph.types import RelativePoseMeasurement

STEPS = 300
# (start pose in the world, v_mps, omega_radps): two agents turning, so ranges see geometry
MOTION: Motion = {"a": ((0.0, 0.0, 0.0), 0.5, 0.1), "b": ((3.0, 1.0, 1.0), 0.4, -0.15)}
ROOM_OVER_M = np.array([8.0, 0.0])  # the aliased place: the same room, 8 m along x


def _truth() -> dict[str, np.ndarray]:
    return unicycle_truth(MOTION, STEPS)  # (STEPS + 1, 3) per agent


def _evidence(truth: dict[str, np.ndarray], *, with_ranges: bool) -> FleetEvidence:
    return two_agent_evidence(MOTION, truth, with_ranges=with_ranges)


def _match(
    truth, k_a: int, k_b: int, *, false: bool = False, rooms: int = 1
) -> RelativePoseMeasurement:
    """T_a_b between the keyframes at steps k_a, k_b; `false`: b taken for `rooms` rooms over."""
    pose_b = truth["b"][k_b].copy()
    if false:
        pose_b[:2] += rooms * ROOM_OVER_M
    return RelativePoseMeasurement(
        agent_a="a",
        agent_b="b",
        stamp_a_s=k_a * DT_S,
        stamp_b_s=k_b * DT_S,
        T_a_b_xyt=se2.between(truth["a"][k_a], pose_b),
        cov_xyt=np.diag([0.05**2, 0.05**2, 0.02**2]),
        confidence=0.9,
        provenance="test",
    )


@pytest.fixture(scope="module")
def truth():
    return _truth()


def _pair(ev, matches) -> PairEvidence:
    pair = PairEvidence("a")
    for m in matches:
        pair.add(ev, m)
    return pair


KEYFRAMES = [(40, 60), (80, 100), (120, 140), (160, 180), (200, 220)]


def test_true_matches_agree_with_the_ranges_and_are_verified(truth):
    ev = _evidence(truth, with_ranges=True)
    verdict = verify(ev, _pair(ev, [_match(truth, *k) for k in KEYFRAMES[:3]]))
    assert verdict.reason == "verified" and len(verdict.accepted) == 3
    assert verdict.range_median_m is not None and verdict.range_median_m < 0.01


def test_planted_false_hypothesis_is_refused_by_the_ranges(truth):
    ev = _evidence(truth, with_ranges=True)
    false = [_match(truth, *k, false=True) for k in KEYFRAMES]
    pair = _pair(ev, false)
    assert len(pair.largest_clique()) == len(false)  # mutually consistent, as in a repeated room
    verdict = verify(ev, pair)
    assert verdict.reason == "ranges" and verdict.accepted == []
    assert verdict.range_median_m is not None and verdict.range_median_m > 1.0


def test_true_clique_wins_over_planted_false_ones_mixed_in(truth):
    ev = _evidence(truth, with_ranges=True)
    mixed = [_match(truth, *k, false=True) for k in KEYFRAMES[:2]]
    mixed += [_match(truth, *k) for k in KEYFRAMES[2:]]
    verdict = verify(ev, _pair(ev, mixed))
    assert verdict.reason == "verified"
    assert {m.stamp_a_s for m in verdict.accepted} == {k[0] * DT_S for k in KEYFRAMES[2:]}


def test_a_single_aliased_pair_of_keyframes_is_not_enough(truth):
    ev = _evidence(truth, with_ranges=True)
    k_a, k_b = KEYFRAMES[0]
    same_keyframe = [_match(truth, k_a, k_b), _match(truth, k_a, k_b + 1)]
    assert verify(ev, _pair(ev, same_keyframe)).reason == "support"


def test_without_ranges_more_support_is_needed_and_a_rival_refuses(truth):
    ev = _evidence(truth, with_ranges=False)
    true = [_match(truth, *k) for k in KEYFRAMES]
    assert verify(ev, _pair(ev, true[:3])).reason == "no_ranges"
    assert verify(ev, _pair(ev, true)).reason == "verified"
    rival = [_match(truth, *k, false=True) for k in KEYFRAMES]
    assert verify(ev, _pair(ev, true + rival)).reason == "ambiguous"


def test_silence_refutes_an_aliased_hypothesis_that_puts_two_radios_within_reach(truth):
    # b is really 40 m away, beyond both radios' 20 m reach: they never range. Five aliased
    # matches take b for being at the near place (2-13 m from a), which would have ranged.
    far = {"a": truth["a"], "b": truth["b"] + np.array([40.0, 0.0, 0.0])}
    true = [_match(far, *k) for k in KEYFRAMES]
    aliased = [_match(far, *k, false=True, rooms=-5) for k in KEYFRAMES]  # 5 x -8 m: the near b
    radios = two_agent_evidence(MOTION, far, with_ranges=False, range_reach_m=20.0)
    close, silent = radios.unheard("a", "b", _pair(radios, aliased).H[0], [4.0, 22.0])
    assert close >= 10 and silent == close
    assert radios.unheard("a", "b", _pair(radios, true).H[0], [4.0, 22.0]) == (0, 0)
    verdict = verify(radios, _pair(radios, aliased))
    assert verdict.reason == "ranges" and verdict.accepted == []
    assert verify(radios, _pair(radios, true)).reason == "verified"  # far apart: silence agrees
    # without a declared reach, silence says nothing and the aliased clique passes as before
    mute = two_agent_evidence(MOTION, far, with_ranges=False)
    assert verify(mute, _pair(mute, aliased)).reason == "verified"


def test_ranges_bound_the_distance_of_two_keyframes(truth):
    ev = _evidence(truth, with_ranges=True)
    k = 100
    true_m = float(np.hypot(*(truth["a"][k, :2] - truth["b"][k, :2])))
    bound = ev.min_distance_m("a", k * DT_S, "b", k * DT_S)
    assert bound == pytest.approx(true_m, abs=1e-9)  # a range at that very stamp
    # keyframes far apart in time: still a lower bound (ranges minus the paths walked since)
    for k_b in range(0, STEPS + 1, 25):
        d = float(np.hypot(*(truth["a"][k, :2] - truth["b"][k_b, :2])))
        later = ev.min_distance_m("a", k * DT_S, "b", k_b * DT_S)
        assert later is not None and later <= d + 1e-9
    assert _evidence(truth, with_ranges=False).min_distance_m("a", 1.0, "b", 1.0) is None


def test_a_larger_aliased_clique_that_the_ranges_refute_does_not_hide_the_true_one(truth):
    """Repeated rooms give more mutually consistent false matches than true ones (dev seed
    2001: 19 against 7); the refuted clique is set aside and the next one is verified."""
    ev = _evidence(truth, with_ranges=True)
    false = [_match(truth, *k, false=True) for k in KEYFRAMES]
    true = [_match(truth, *k) for k in [(60, 80), (100, 120), (140, 160)]]
    pair = _pair(ev, false + true)
    assert len(pair.largest_clique()) == len(false)
    verdict = verify(ev, pair)
    assert verdict.reason == "verified"
    assert {m.stamp_a_s for m in verdict.accepted} == {m.stamp_a_s for m in true}
    # with one clique per verification (as before) the refuted one hides it
    one = FleetEvidence(ev.settings.model_copy(update={"max_cliques": 1}))
    one.tracks, one.ranges, one.ranging_s = ev.tracks, ev.ranges, ev.ranging_s
    assert verify(one, _pair(one, false + true)).reason == "ranges"


def test_two_refuted_cliques_verify_nothing(truth):
    ev = _evidence(truth, with_ranges=True)
    one_room = [_match(truth, *k, false=True) for k in KEYFRAMES]
    two_rooms = [_match(truth, *k, false=True, rooms=2) for k in [(60, 80), (100, 120), (140, 160)]]
    pair = _pair(ev, one_room + two_rooms)
    assert len(pair.largest_clique(np.arange(8) >= 5)) == 3  # the second clique is one
    verdict = verify(ev, pair)
    assert verdict.reason == "ranges" and verdict.accepted == []
