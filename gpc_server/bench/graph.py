"""Back-end benchmarks: consistency (ANEES), speed against bare GTSAM, g2o, robustness.

Each function returns a plain JSON-ready dict; `gpc bench ...` (gpc_server/cli/bench_graph.py)
only parses options and prints. Every ratio compares two things measured in the same run.
"""

from __future__ import annotations

import gc
import gzip
import itertools
import multiprocessing as mp
import resource
import time
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
from scipy.stats import chi2

from api.schemas import OdometryNoise
from gpc_server import se2
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.methods import make_estimator, run_method
from gpc_server.metrics import NEES_DOF, nees_stats, nees_xyt, rmse_m
from gpc_server.odometry import odometry_increment
from gpc_server.runlog import RunLog
from gpc_server.sim import simulate

# Gaussian, control-independent odometry noise: the graph's noise model is then the truth's.
MATCHED_NOISE = OdometryNoise(v_frac=0.0, omega_frac=0.0, v_floor_mps=0.05, omega_floor_radps=0.05)


def consistency(
    runs: int, *, agents: int = 4, steps: int = 150, seed0: int = 1000
) -> dict[str, Any]:
    """ANEES of the final smoothed pose of every agent over `runs` seeded simulations.

    The simulation's noise is Gaussian and the estimator's noise models equal it (odometry
    `MATCHED_NOISE`, UWB sigma 0.133 m both sides, start poses known exactly). NEES is eq. (21),
    not divided by the dimension: a consistent estimator scores 3.
    """
    cfg = GPCConfig(graph={"prior_sigma_xy_m": 1e-4, "prior_sigma_theta_rad": 1e-4})
    nees: list[float] = []
    per_run: list[float] = []
    for k in range(runs):
        run = simulate(
            SimConfig(
                world="outdoor",
                agents=agents,
                steps=steps,
                seed=seed0 + k,
                odometry_noise=MATCHED_NOISE,
                sensor="radio",
                radio_beacons=1,
                threads=1,
            )
        )
        est = run_method("odom-range", run, cfg).estimates
        run_nees = []
        for agent, gt in run.truth_trajectories().items():
            cov = est[agent].cov_xyt
            assert cov is not None
            run_nees.append(float(nees_xyt(est[agent].xyt[-1:], gt.xyt[-1:], cov[-1:])[0]))
        nees += run_nees
        per_run.append(float(np.mean(run_nees)))
    stats = nees_stats(np.array(nees))
    assert stats.nees_mean is not None and stats.anees_bounds_95 is not None
    anees, (lo, hi) = stats.nees_mean, stats.anees_bounds_95
    run_lo, run_hi = chi2.ppf([0.025, 0.975], NEES_DOF * runs) / runs
    return {
        "runs": runs,
        "agents": agents,
        "steps": steps,
        "n_poses": stats.n_poses,
        "anees": anees,
        "bounds": [lo, hi],
        "inside_bounds": bool(lo <= anees <= hi),
        "bounds_one_pose_per_run": [float(run_lo), float(run_hi)],
        "inside_7815_frac": stats.inside_7815_frac,
        "note": "NEES is eq. (21), not divided by the dimension: consistent scores 3",
    }


# --- speed ----------------------------------------------------------------------------------


class _RecordingISAM2:
    """Forwards to an ISAM2 and keeps the (factors, values) updates it was given since `take()`.

    Graphs and values are kept by reference, not copied: FleetGraph hands iSAM2 a fresh graph and
    Values on every update and never touches them again (`_speed` checks the totals afterwards),
    so recording adds one list append to our timed region. Other attributes are looked up on the
    ISAM2 once and then cached here, so reads through the wrapper cost what they cost bare.
    """

    def __init__(self, inner: gtsam.ISAM2) -> None:
        self._inner = inner
        self._updates: list[tuple[Any, Any]] = []

    def take(self) -> list[tuple[Any, Any]]:
        updates, self._updates = self._updates, []
        return updates

    def update(self, graph: Any = None, values: Any = None) -> Any:
        self._updates.append((graph, values))
        if graph is None:
            return self._inner.update()
        return self._inner.update(graph, values)

    def __getattr__(self, name: str) -> Any:
        value = getattr(self._inner, name)
        setattr(self, name, value)
        return value


class _GCClock:
    """Thread CPU time (ms) spent in garbage collections since it was made (gc.callbacks)."""

    def __init__(self) -> None:
        self.ms, self._t0 = 0.0, 0.0
        gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.thread_time()
        else:
            self.ms += (time.thread_time() - self._t0) * 1e3

    def stop(self) -> None:
        gc.callbacks.remove(self._callback)


def _xyt(isam: gtsam.ISAM2, key: int) -> np.ndarray:
    p = isam.calculateEstimatePose2(key)
    return np.array([p.x(), p.y(), p.theta()])


def _speed_child(agents: int, steps: int, seed: int, with_rebase: bool, queue: Any) -> None:
    queue.put(_speed(agents, steps, seed, with_rebase=with_rebase))


def _speed_ops(run: RunLog) -> dict[float, tuple[list[Any], list[Any]]]:
    """Per stamp: [(agent, delta, cov)] odometry and [(agent, other, range)] ranges, decoded."""
    steps_ops: dict[float, tuple[list[Any], list[Any]]] = {}
    for p in run.packets:
        odometry, ranges = steps_ops.setdefault(p.stamp_s, ([], []))
        if p.odometry is not None:
            delta, cov = odometry_increment(p.odometry, run.agents[p.agent_id].odometry_noise)
            odometry.append((p.agent_id, delta, cov))
        ranges += [(p.agent_id, r.to_agent, r.range_m) for r in p.ranges]
    return steps_ops


class _BareISAM2:
    """The bare loop: an ISAM2 with our parameters, fed the updates our layer made, as they are."""

    def __init__(self, graph_cfg: Any) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(graph_cfg.relinearize_threshold)
        params.relinearizeSkip = graph_cfg.relinearize_skip
        self.isam = gtsam.ISAM2(params)
        self.factors = self.values = 0
        self._range_models: dict[float, Any] = {}

    def step(self, updates: list[tuple[Any, Any]]) -> None:
        for graph, values in updates:
            if graph is None:
                self.isam.update()
            else:
                self.isam.update(graph, values)

    def count(self, updates: list[tuple[Any, Any]]) -> None:
        self.factors += sum(g.size() for g, _ in updates if g is not None)
        self.values += sum(v.size() for _, v in updates if v is not None)

    def build_step(self, plain: list[tuple[list[Any], list[Any]] | None]) -> None:
        """The hand-written GTSAM loop: build the same factors and initial values from their
        plain numbers (see `plain_updates`), then update, as a user would without our layer."""
        for update in plain:
            if update is None:
                self.isam.update()
                continue
            factors, values = update
            graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
            for kind, k1, k2, measured, noise in factors:
                if kind == "prior":
                    model = gtsam.noiseModel.Gaussian.Covariance(noise)
                    graph.add(gtsam.PriorFactorPose2(k1, gtsam.Pose2(*measured), model))
                elif kind == "between":
                    model = gtsam.noiseModel.Gaussian.Covariance(noise)
                    graph.add(gtsam.BetweenFactorPose2(k1, k2, gtsam.Pose2(*measured), model))
                else:  # one model per sigma, as our layer shares them (noise.scalar_sigma)
                    iso = self._range_models.get(noise)
                    if iso is None:
                        iso = self._range_models[noise] = gtsam.noiseModel.Isotropic.Sigma(1, noise)
                    graph.add(gtsam.RangeFactorPose2(k1, k2, measured, iso))
            for key, x, y, theta in values:
                # the keyword picks the Pose2 overload at once, as in our layer
                initial.insert(j=key, pose2=gtsam.Pose2(x, y, theta))
            self.isam.update(graph, initial)

    def readout(self, keys: list[int]) -> None:
        """What `FleetGraph.latest_estimates` asks iSAM2 for, on the same keys."""
        self.isam.jointMarginalCovariance(gtsam.KeyVector(keys))
        for key in keys:
            self.isam.calculateEstimatePose2(key)


def _cov(factor: Any) -> np.ndarray:
    model = factor.noiseModel()
    if not isinstance(model, gtsam.noiseModel.Gaussian):  # e.g. a robust kernel
        raise TypeError(f"bench graph: no plain form for noise {type(model).__name__}")
    return np.asarray(model.covariance())


def plain_updates(updates: list[tuple[Any, Any]]) -> list[tuple[list[Any], list[Any]] | None]:
    """The numbers behind recorded iSAM2 updates: per factor (kind, key, key, measurement,
    covariance or sigma), per initial value (key, x, y, theta). Only the factor types the speed
    scenario makes (keyframe odometry, UWB ranges); anything else is an error, not a skip."""
    out: list[tuple[list[Any], list[Any]] | None] = []
    for graph, values in updates:
        if graph is None:
            out.append(None)
            continue
        factors: list[Any] = []
        for i in range(graph.size()):
            f = graph.at(i)
            keys = list(f.keys())
            k1, k2 = keys[0], keys[-1]
            if isinstance(f, gtsam.PriorFactorPose2):
                m = f.prior()
                factors.append(("prior", k1, k1, (m.x(), m.y(), m.theta()), _cov(f)))
            elif isinstance(f, gtsam.BetweenFactorPose2):
                m = f.measured()
                factors.append(("between", k1, k2, (m.x(), m.y(), m.theta()), _cov(f)))
            elif isinstance(f, gtsam.RangeFactorPose2):
                factors.append(("range", k1, k2, f.measured(), f.noiseModel().sigmas()[0]))
            else:
                raise TypeError(f"bench graph: no plain form for {type(f).__name__}")
        keys = list(values.keys())  # gtsam.Values is not iterable
        poses = [(k, values.atPose2(k)) for k in keys]
        out.append((factors, [(k, p.x(), p.y(), p.theta()) for k, p in poses]))
    return out


def _speed(agents: int, steps: int, seed: int, *, with_rebase: bool = False) -> dict[str, Any]:
    """Per-stamp cost of `graph.FleetGraph` and of a bare iSAM2 given the same updates.

    Timed for ours, per stamp (`ratio`): `FleetGraph.add_step` with the stamp's packets (the
    compiled per-packet work of graph/agent_state.py: composition of the increments and their
    covariance, odometry history, keyframe decisions, range thinning; then the keyframes and
    the ranges kept, with their initial guesses read from iSAM2 and their factors built) and
    `update()` (graph assembly and the iSAM2 update). The same layer through its per-packet
    calls (`add_odometry` for every agent, `add_range` for every range, `update()`), on a graph
    of its own, is a fourth side (`ratio_per_packet`). Not timed: simulation, packet decoding,
    the odometry increment with its covariance (`odometry_increment`) and packing a stamp's
    packets (`FleetGraph.step_packets`), done before the loop.

    Two bare sides, each its own iSAM2 with our parameters, fed what our layer handed its iSAM2
    at that stamp (recorded by reference), so the factors, their order and the linearisation
    points are identical:
    - the bare GTSAM loop (`bare_*`, `ratio`: the issue's baseline): timed, it builds the same
      `BetweenFactorPose2` / `RangeFactorPose2` factors, noise models and initial `Values` from
      their plain numbers (measurement, covariance or sigma, key, x, y, theta; read off the
      recorded graph untimed by `plain_updates`) and calls `ISAM2.update`: what a user writes
      by hand given the keyframed measurements. It does not decide keyframes, compose
      odometry, thin ranges or compute guesses: that is the work of our layer it measures.
    - update only (`update_only_*`, `ratio_update_only`): timed, only `ISAM2.update(graph,
      values)` with the recorded objects themselves; a stricter floor that charges factor
      construction to our layer too.
    The sides run interleaved, stamp by stamp, so that a shared, noisy machine slows all alike;
    the clock is the thread's CPU time (`time.thread_time`), which leaves out time the process
    spends descheduled (wall-clock figures are kept under `*_wall`). Their order within a stamp
    cycles through all 24 permutations of the four, stamp after stamp: whichever side runs after
    another finds some of the same code and data in the caches, and a fixed order gave that to
    the same side every time (with ours always first, `ratio` read about 0.07 higher than with
    ours last at 6 agents; docs/graph.md). So the bare sides cannot wait for what ours makes at
    that stamp: they are fed the updates recorded by the `ours_phases` pass that runs first, and
    our layer, run again here through either API, must make the same ones (checked per stamp,
    untimed, and both final estimates against the update-only side's, bit for bit).

    After every stamp all sides read the latest pose and joint marginal of every agent, untimed
    for the ratio (ours: `latest_estimates()`, bare: the same iSAM2 calls on the same keys), so
    both iSAM2s run the identical call sequence: the back-substitution that reading an estimate
    triggers then happens outside the timed region on both sides, not on one only.

    Everything made before the timed loop (the simulated run, its decoded packets, imported
    modules: ~2e5 objects) is frozen out of the garbage collector (`gc.freeze`): a full
    collection is triggered by whichever side allocates when it comes due (mostly ours, it
    allocates most), and walking those objects cost 20-30 ms each, ~3 per 20-agent run, which
    measured the bench's heap, not either side. Collections of what the sides allocate in the
    loop still count where they happen.

    `ours_phases` (see `_ours_phases`) says where our side's time goes: a first pass of our
    layer alone, its `add_step` and `update` calls timed apart.

    Rebases (`graph.rebase_every_factors`, snapshots) are off in the interleaved loop; with
    `with_rebase` (and rebases on in the config) ours runs once more alone afterwards, rebases
    on (`*_default_config`: slow at 100 agents, each rebase re-solves the whole graph).
    """
    from graph.fleet_graph import FleetGraph

    run = simulate(
        SimConfig(
            world="outdoor",
            agents=agents,
            steps=steps,
            seed=seed,
            sensor="radio",
            radio_beacons=1,
            comm_range_m=15.0,
            threads=1,
        )
    )
    cfg = GPCConfig()
    default_graph = cfg.graph
    # a rebase swaps in a fresh iSAM2 (snapshots, graph/graph_state.py): off here, so that all
    # sides keep one iSAM2 fed the identical updates; with it, measured apart (`*_default_*`)
    cfg.graph = cfg.graph.model_copy(update={"rebase_every_factors": None})
    steps_ops = _speed_ops(run)
    packets = _speed_packets(run, steps_ops, cfg.graph)
    # first our layer alone (`ours_phases`), recording what it hands iSAM2 at every stamp: the
    # bare sides are fed these updates, so each side can take any place in a stamp's order
    phases, recorded, last_keys = _ours_phases(run, packets, cfg.graph)
    fg, fp = FleetGraph(cfg.graph), FleetGraph(cfg.graph)  # per stamp / per packet
    recorder = _RecordingISAM2(fg._isam)  # noqa: SLF001 - record what our layer hands iSAM2
    fg._isam = recorder  # type: ignore[assignment]  # noqa: SLF001
    recorder_p = _RecordingISAM2(fp._isam)  # noqa: SLF001
    fp._isam = recorder_p  # type: ignore[assignment]  # noqa: SLF001
    bare = _BareISAM2(cfg.graph)
    loop = _BareISAM2(cfg.graph)
    for graph in (fg, fp):
        _add_agents(graph, run)
        graph.update()
    for side in (bare, loop):  # the agents' priors, before the timed loop
        side.step(recorded[0])
        side.count(recorded[0])
    recorder.take()
    recorder_p.take()
    plain = [plain_updates(updates) for updates in recorded]
    # The simulated run, its decoded packets and the imported modules (~2e5 objects) belong to
    # neither side: frozen out of the garbage collector, so that a full collection triggered
    # inside a timed region does not walk them (before: ~3 per 20-agent run, mostly charged
    # to ours, the side that allocates most). The collector stays on for everything the sides
    # allocate from here on.
    gc.collect()
    gc.freeze()
    sides = ("ours", "bare", "loop", "packet")
    ms: dict[str, list[float]] = {k: [] for s in sides for k in (s, f"{s}_wall")}
    marg_ms, bare_marg_ms = [], []
    clock, wall = time.thread_time, time.perf_counter
    gc_clock = _GCClock()
    gc_ms = dict.fromkeys(sides, 0.0)

    def run_ours(step: Any) -> None:
        g0 = gc_clock.ms
        t0, w0 = clock(), wall()
        fg.add_step(step)
        fg.update()
        ms["ours"].append((clock() - t0) * 1e3)
        ms["ours_wall"].append((wall() - w0) * 1e3)
        gc_ms["ours"] += gc_clock.ms - g0
        t1 = clock()
        fg.latest_estimates()
        marg_ms.append((clock() - t1) * 1e3)

    def run_packets(stamp: float, odometry: list[Any], ranges: list[Any]) -> None:
        g0 = gc_clock.ms
        t0, w0 = clock(), wall()
        for agent, delta, cov in odometry:
            fp.add_odometry(agent, stamp, delta, cov)
        for agent, other, range_m in ranges:
            fp.add_range(agent, other, stamp, range_m, 0.133)
        fp.update()
        ms["packet"].append((clock() - t0) * 1e3)
        ms["packet_wall"].append((wall() - w0) * 1e3)
        gc_ms["packet"] += gc_clock.ms - g0
        fp.latest_estimates()

    def run_bare(updates: list[Any], last: list[int]) -> None:
        g0 = gc_clock.ms
        t0, w0 = clock(), wall()
        bare.step(updates)
        ms["bare"].append((clock() - t0) * 1e3)
        ms["bare_wall"].append((wall() - w0) * 1e3)
        gc_ms["bare"] += gc_clock.ms - g0
        t1 = clock()
        bare.readout(last)
        bare_marg_ms.append((clock() - t1) * 1e3)
        bare.count(updates)

    def run_loop(update: list[Any], updates: list[Any], last: list[int]) -> None:
        g0 = gc_clock.ms
        t0, w0 = clock(), wall()
        loop.build_step(update)
        ms["loop"].append((clock() - t0) * 1e3)
        ms["loop_wall"].append((wall() - w0) * 1e3)
        gc_ms["loop"] += gc_clock.ms - g0
        loop.readout(last)
        loop.count(updates)

    # the four sides in turn in every place: stamp k runs them in the k-th of the 24 orders
    orders = list(itertools.permutations(range(4)))
    for k, stamp in enumerate(sorted(steps_ops)[1:], start=1):
        odometry, ranges = steps_ops[stamp]
        updates, last = recorded[k], last_keys[k]
        for side_index in orders[k % len(orders)]:
            if side_index == 0:
                run_ours(packets[stamp])
            elif side_index == 1:
                run_bare(updates, last)
            elif side_index == 2:
                run_loop(plain[k], updates, last)
            else:
                run_packets(stamp, odometry, ranges)
        # both of ours made what the pass alone made (checked untimed)
        for made in (recorder.take(), recorder_p.take()):
            if [_sizes(u) for u in made] != [_sizes(u) for u in updates]:
                raise AssertionError(f"bench graph: our layer's updates differ at stamp {stamp}")
    gc_clock.stop()
    gc.unfreeze()
    counts = fg.counts()
    # identical factors: every factor and initial value our layer holds went to the bare iSAM2
    for side in (bare, loop):
        assert side.factors == counts["factors"] and side.values == counts["keyframes"], "mismatch"
    # the rebuilt factors are the recorded ones: both bare iSAM2s reach the same estimate (not
    # bit for bit: a covariance read back from a noise model is its square-root information
    # inverted again, a few ulp off)
    last = [fg.keyframe_keys(a)[-1] for a in run.agents]
    gap = max(
        float(np.abs(se2.log(se2.between(_xyt(bare.isam, k), _xyt(loop.isam, k)))).max())
        for k in last
    )
    assert gap < 1e-6, f"bare loop diverged from the recorded updates by {gap}"
    # and our layer's iSAM2, fed by itself, is the update-only one's, fed the first pass's
    for ours_isam in (recorder._inner, recorder_p._inner):  # noqa: SLF001
        assert all((_xyt(ours_isam, k) == _xyt(bare.isam, k)).all() for k in last), "differs"
    total = {k: float(np.sum(v)) for k, v in ms.items()}
    result = {
        "agents": agents,
        "steps": len(ms["ours"]),
        "ours_ms_median": float(np.median(ms["ours"])),
        "bare_ms_median": float(np.median(ms["loop"])),
        "ours_ms_mean": float(np.mean(ms["ours"])),
        "bare_ms_mean": float(np.mean(ms["loop"])),
        "ratio": total["ours"] / total["loop"],
        "ratio_wall": total["ours_wall"] / total["loop_wall"],
        "update_only_ms_median": float(np.median(ms["bare"])),
        "update_only_ms_mean": float(np.mean(ms["bare"])),
        "ratio_update_only": total["ours"] / total["bare"],
        "ratio_update_only_wall": total["ours_wall"] / total["bare_wall"],
        "per_packet_ms_median": float(np.median(ms["packet"])),
        "ratio_per_packet": total["packet"] / total["loop"],
        "ratio_per_packet_wall": total["packet_wall"] / total["loop_wall"],
        "marginals_ms_median": float(np.median(marg_ms)),
        "bare_marginals_ms_median": float(np.median(bare_marg_ms)),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "factors": int(counts["factors"]),
        "gc_ms": {
            "ours": gc_ms["ours"],
            "per_packet": gc_ms["packet"],
            "bare_loop": gc_ms["loop"],
            "update_only": gc_ms["bare"],
        },
        "note": "ratio = total thread CPU time of our graph layer (FleetGraph.add_step with a "
        "stamp's packets, then update()) / that of a bare GTSAM loop "
        "building the identical factors and values from their numbers and updating iSAM2; "
        "ratio_update_only = ours / bare ISAM2.update calls on the recorded objects; "
        "ratio_per_packet: our layer through its per-packet calls (add_odometry, add_range) "
        "instead, on its own graph; "
        "interleaved per stamp, the four sides' order cycling through all 24 permutations, "
        "bare sides fed the updates ours made in its ours_phases pass (*_wall: wall clock); "
        "medians include stamps where keyframing adds nothing; objects made before the timed "
        "loop are frozen out of the garbage collector (gc.freeze), gc_ms: collections inside "
        "each side's timed region; "
        "rebases off; *_default_config (--with-rebase): ours alone with the default config "
        "(rebases on), run after the interleaved loop, against the same bare loop total; "
        "ours_phases: ours alone, first, split into its add_step and update calls "
        "(iSAM2 update timed apart), shares of that pass's total",
    }
    result["ours_phases"] = phases
    if with_rebase and default_graph.rebase_every_factors is not None:
        ours_default_ms, rebases = _ours_alone(run, packets, default_graph)
        result["ours_default_config_ms_mean"] = float(np.mean(ours_default_ms))
        result["ratio_default_config"] = float(np.sum(ours_default_ms)) / total["loop"]
        result["rebases_default_config"] = rebases
    return result


class _TimedISAM2(_RecordingISAM2):
    """A `_RecordingISAM2` that also sums the thread CPU time (ms) of the updates it forwards."""

    def __init__(self, inner: gtsam.ISAM2) -> None:
        super().__init__(inner)
        self.ms = 0.0

    def update(self, graph: Any = None, values: Any = None) -> Any:
        t0 = time.thread_time()
        try:
            return super().update(graph, values)
        finally:
            self.ms += (time.thread_time() - t0) * 1e3


def _add_agents(fg: Any, run: RunLog) -> None:
    """The run's agents at their known start poses (set-up, outside every timed region)."""
    for a, spec in run.agents.items():
        sp = spec.start_pose
        assert sp is not None
        fg.add_agent(a, np.array([sp.x, sp.y, sp.theta]), stamp_s=0.0)


def _sizes(update: tuple[Any, Any]) -> tuple[int | None, int | None]:
    """(factors, values) of one recorded iSAM2 update (None: a bare `update()`)."""
    graph, values = update
    return (None if graph is None else graph.size(), None if values is None else values.size())


def _speed_packets(
    run: RunLog, steps_ops: dict[float, tuple[list[Any], list[Any]]], graph_cfg: Any
) -> dict[float, Any]:
    """Each stamp's packets as `FleetGraph.add_step` takes them (`step_packets`: the ids turned
    into the graph's agent indices, the same in every graph made by `_add_agents`), made once
    before every timed loop, as the packets' decoding is."""
    from graph.fleet_graph import FleetGraph

    fg = FleetGraph(graph_cfg)
    _add_agents(fg, run)
    return {
        stamp: fg.step_packets(stamp, odometry, [(a, b, r, 0.133) for a, b, r in ranges])
        for stamp, (odometry, ranges) in steps_ops.items()
    }


def _ours_phases(
    run: RunLog, packets: dict[float, Any], graph_cfg: Any
) -> tuple[dict[str, Any], list[list[tuple[Any, Any]]], list[list[int]]]:
    """Where our layer's time goes: FleetGraph alone, before the interleaved loop, on the same
    stamps and config (rebases off), with the same untimed readout after each stamp.

    Per stamp two clocks (thread CPU time): `add_step` (the compiled per-packet work, then the
    keyframes it closed and the ranges it kept, built in GTSAM) and `update()`; inside
    `update()` the iSAM2 update calls are timed apart (`isam2_update_ms`; `update_python_ms` is
    the rest: graph assembly and bookkeeping). `*_share`: each part's fraction of this pass's
    total. Alone, our layer does not run as it does interleaved with the bare iSAM2s (their
    work evicts its caches), so compare the shares, not `total_ms`, with the interleaved `ratio`.

    Also returns what this pass handed iSAM2, per step (step 0: the agents' priors, then one per
    stamp), and the latest keyframe key of every agent after each step: `_speed` feeds the bare
    sides these, and checks that our layer, run again, makes the same.
    """
    from graph.fleet_graph import FleetGraph

    fg = FleetGraph(graph_cfg)
    timed = _TimedISAM2(fg._isam)  # noqa: SLF001 - time the iSAM2 updates our layer makes
    fg._isam = timed  # type: ignore[assignment]  # noqa: SLF001
    _add_agents(fg, run)
    fg.update()
    recorded = [timed.take()]
    last_keys = [[fg.keyframe_keys(a)[-1] for a in run.agents]]
    timed.ms = 0.0
    ms = {"step_ms": 0.0, "update_ms": 0.0}
    n_odometry = n_ranges = 0
    clock = time.thread_time
    gc.collect()
    gc.freeze()  # as in `_speed`
    for stamp in sorted(packets)[1:]:
        step = packets[stamp]
        t0 = clock()
        fg.add_step(step)
        t1 = clock()
        fg.update()
        t2 = clock()
        ms["step_ms"] += (t1 - t0) * 1e3
        ms["update_ms"] += (t2 - t1) * 1e3
        n_odometry += len(step.odometry)
        n_ranges += len(step.range_m)
        fg.latest_estimates()
        recorded.append(timed.take())
        last_keys.append([fg.keyframe_keys(a)[-1] for a in run.agents])
    gc.unfreeze()
    counts = fg.counts()
    out: dict[str, Any] = dict(ms)
    out["isam2_update_ms"] = timed.ms
    out["update_python_ms"] = ms["update_ms"] - timed.ms
    out["total_ms"] = sum(ms.values())
    for k in ("step_ms", "update_python_ms", "isam2_update_ms"):
        out[k.replace("_ms", "_share")] = out[k] / out["total_ms"]
    out["odometry_packets"] = n_odometry
    out["range_calls"] = n_ranges
    out["ranges_thinned"] = int(counts.get("ranges_thinned", 0))
    out["keyframes"] = int(counts["keyframes"])
    return out, recorded, last_keys


def _ours_alone(run: RunLog, packets: dict[float, Any], graph_cfg: Any) -> tuple[list[float], int]:
    """Per-stamp thread CPU time (ms) of FleetGraph alone, as timed in `_speed` (same readout
    after each stamp, untimed), and how many rebases it made."""
    from graph.fleet_graph import FleetGraph

    fg = FleetGraph(graph_cfg)
    _add_agents(fg, run)
    isam, rebases, out = fg._isam, 0, []  # noqa: SLF001 - a rebase swaps in a fresh iSAM2
    clock = time.thread_time
    gc.collect()
    gc.freeze()  # as in `_speed`
    for stamp in sorted(packets)[1:]:
        t0 = clock()
        fg.add_step(packets[stamp])
        fg.update()
        out.append((clock() - t0) * 1e3)
        fg.latest_estimates()
        if fg._isam is not isam:  # noqa: SLF001
            isam, rebases = fg._isam, rebases + 1  # noqa: SLF001
    gc.unfreeze()
    return out, rebases


def speed(
    agent_counts: list[int], *, steps: int = 200, seed: int = 5, with_rebase: bool = False
) -> list[dict[str, Any]]:
    """Per-step cost of our graph layer vs a bare iSAM2 loop given the identical factors.

    Each agent count runs in a fresh process, so `peak_rss_mb` is that run's own peak.
    `with_rebase`: also time ours alone with the config's rebases (see `_speed`).
    """
    ctx = mp.get_context("spawn")
    out = []
    for n in agent_counts:
        queue = ctx.Queue()
        proc = ctx.Process(target=_speed_child, args=(n, steps, seed, with_rebase, queue))
        proc.start()
        out.append(queue.get())
        proc.join()
    return out


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _long_child(steps: int, window_s: float | None, queue: Any) -> None:
    run = simulate(
        SimConfig(
            world="outdoor",
            agents=6,
            steps=steps,
            seed=9,
            sensor="radio",
            radio_beacons=1,
            threads=1,
        )
    )
    cfg = GPCConfig(fusion={"window_s": window_s})
    est = make_estimator("odom-range", run.header.meta, cfg)
    for spec in run.header.agents:
        est.add_agent(spec)
    block = 6 * 1000
    rss, step_ms = [], []
    t0 = time.perf_counter()
    for i, p in enumerate(run.packets, start=1):
        est.ingest(p)
        if i % block == 0:
            step_ms.append((time.perf_counter() - t0) * 1e3 / 1000)
            rss.append(_rss_mb())
            t0 = time.perf_counter()
    truth = run.truth_trajectories()
    queue.put(
        {
            "window_s": window_s,
            "steps": steps,
            "rss_mb_per_1000_steps": rss,
            "step_ms_per_1000_steps": step_ms,
            "rmse_m": rmse_m(est.trajectories(), truth).rmse_m,
            "factors": est.stats()["counts"].get("factors"),
        }
    )


def long_run(steps: int, window_s: float = 60.0) -> list[dict[str, Any]]:
    """Memory and step time over a long 6-agent run: the default (full smoothing with keyframing
    and range thinning) against windowed re-anchoring every `window_s`."""
    ctx = mp.get_context("spawn")
    out = []
    for w in (None, window_s):
        queue = ctx.Queue()
        proc = ctx.Process(target=_long_child, args=(steps, w, queue))
        proc.start()
        out.append(queue.get())
        proc.join()
    return out


# --- g2o ------------------------------------------------------------------------------------


def g2o(names: list[str], data_dir: Path) -> list[dict[str, Any]]:
    """Our g2o path (graph.g2o + graph.batch.solve_lm) vs bare gtsam.readG2o + LM."""
    from graph.batch import solve_lm
    from graph.g2o import load_g2o

    out = []
    for name in names:
        path = data_dir / "pose_graphs" / f"{name}.g2o.gz"
        t0 = time.perf_counter()
        ours = solve_lm(load_g2o(path))
        ours_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        bare_chi2, bare_iters = _bare_g2o(path)
        bare_s = time.perf_counter() - t0
        out.append(
            {
                "name": name,
                "chi2": ours.chi2,
                "bare_chi2": bare_chi2,
                "rel_diff": abs(ours.chi2 - bare_chi2) / bare_chi2,
                "iterations": ours.iterations,
                "bare_iterations": bare_iters,
                "wall_s": ours_s,
                "bare_wall_s": bare_s,
                "time_ratio": ours_s / bare_s,
            }
        )
    return out


def _bare_g2o(path: Path) -> tuple[float, int]:
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".g2o") as tmp, gzip.open(path, "rt") as src:
        tmp.write(src.read())
        tmp.flush()
        graph, initial = gtsam.readG2o(tmp.name, False)
    graph.add(
        gtsam.PriorFactorPose2(0, initial.atPose2(0), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6))
    )
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-5)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    values = opt.optimize()
    return 2.0 * graph.error(values), opt.iterations()


# --- accuracy and robustness ----------------------------------------------------------------


def robustness(
    runs: int,
    *,
    steps: int = 400,
    fractions: tuple[float, ...] = (0.3, 0.5),
    method: str = "odom-range-icp",
    seed0: int = 1,
) -> dict[str, Any]:
    """RMSE of dead reckoning, odom-range and `method` clean and with false factors injected."""
    rows: dict[str, list[float]] = {}
    for k in range(runs):
        run: RunLog = simulate(SimConfig(agents=6, steps=steps, seed=seed0 + k, threads=0))
        truth = run.truth_trajectories()
        for name, m, frac in [
            ("dead-reckoning", "dead-reckoning", 0.0),
            ("odom-range", "odom-range", 0.0),
            (method, method, 0.0),
            *[(f"{method}+false{f:.0%}", method, f) for f in fractions],
        ]:
            cfg = GPCConfig(fusion={"false_factor_fraction": frac, "false_factor_seed": k})
            rmse = rmse_m(run_method(m, run, cfg).estimates, truth).rmse_m
            assert rmse is not None, "simulated runs have ground truth"
            rows.setdefault(name, []).append(rmse)
    clean = np.array(rows[method])
    result: dict[str, Any] = {
        "runs": runs,
        "steps": steps,
        "agents": 6,
        "rmse_m": {k: float(np.mean(v)) for k, v in rows.items()},
    }
    result["false_factor_rmse_ratio"] = {
        f"{f:.0%}": float(np.max(np.array(rows[f"{method}+false{f:.0%}"]) / clean))
        for f in fractions
    }
    result["rmse_vs_dead_reckoning"] = float(np.mean(clean / np.array(rows["dead-reckoning"])))
    return result
