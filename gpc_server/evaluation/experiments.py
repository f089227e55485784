"""The experiments of sect. 5 as functions that return an `ExperimentResult` (`report.py` saves).

- table1: accuracy (RMSE eq. 20, NEES eq. 21) of GPC, the eight comparison methods and the
  field baselines, per sensor, with one-way ANOVA p-values against GPC (Table 1);
- table2: average time per episode and communication per agent (Table 2);
- ablation: GPC and its four variants (Tables 3-4), on episodes with unknown start frames
  (`eval.frontend_known_start`, default "first": one anchored agent), the only episodes where
  the front-end has work (it associates agents in different frames), `eval.frontend_steps`
  long (default 600 packets: on 300 nothing merged); scored also by the merged fractions, the
  mean time to merge and the all-agents RMSE (`runner.py`); the iSAM2 field baselines that can
  merge frames (range alignment; Scan Context + ICP) are reference rows;
- gestalt-weights: alpha_1..alpha_5 from 0 to 1, the others at 0.2 (Fig. 3), on the same
  unknown-start episodes;
- table1 and table2 keep known start poses (eq. 4 conditions on them, and the eight
  comparison methods cannot calibrate unknown frames); docs/evaluation.md says why;
- estimator-params: Q, R, S from 0.1 to 1, the others at 0.5 (Fig. 4), for GPC, MAS-RDI and
  VIO-UWB-CLSR. A value v scales the sigma the estimator assumes by v / 0.5 (0.5 = the noise
  the agents declare); the simulated data are unchanged. Q: odometry noise, R: the scan
  sensor's noise (lidar range sigma, radio shadowing), S: the inter-agent range sigma;
- qualitative: truth against GPC and the paper's two strongest baselines, per world (Fig. 2).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from api.schemas import AgentSpec, Lidar2DParams, RadioParams
from gpc_server.config import GPCConfig
from gpc_server.evaluation.runner import (
    Episode,
    EpisodeScore,
    MethodSummary,
    episodes,
    run_methods,
)
from gpc_server.methods import METHODS
from gpc_server.methods.baselines import PAPER_NAMES
from gpc_server.runlog import RunLog
from gpc_server.trajectory import Trajectory

GPC = "gpc"
FIELD_BASELINES = ["dead-reckoning", "odom-range", "odom-range-icp"]
ABLATIONS = ["gpc-no-gestalt", "gpc-no-perceiver", "gpc-no-gumbel", "gpc-no-map"]
# the field baselines that can merge unknown frames: reference rows of the ablation tables
MERGING_BASELINES = ["odom-range-icp", "odom-range"]
LABELS = {
    **{v: k for k, v in PAPER_NAMES.items()},
    GPC: "GPC (Ours)",
    "gpc-no-gestalt": "GPC-NoGestalt",
    "gpc-no-perceiver": "GPC-NoPerceiver",
    "gpc-no-gumbel": "GPC-NoGumbel",
    "gpc-no-map": "GPC-NoMAP",
    "dead-reckoning": "Dead reckoning",
    "odom-range": "iSAM2 odometry + ranges",
    "odom-range-icp": "iSAM2 + Scan Context/ICP",
}
STRONGEST = ["vio-uwb-clsr", "mas-rdi"]  # the paper's two strongest baselines (Fig. 2)
EXPERIMENTS = (
    "table1",
    "table2",
    "ablation",
    "gestalt-weights",
    "estimator-params",
    "qualitative",
)


@dataclass(frozen=True)
class EvalPlan:
    """How big: runs per world x sensor, fleet size, sweep grid and swept parameters."""

    runs: int
    agents: int
    steps: int
    worlds: list[str]
    sensors: list[str]
    grid: list[float]  # sweep values
    alphas: list[int]  # which gestalt weights (0-based) the Fig. 3 sweep varies
    params: list[str]  # which of Q, R, S the Fig. 4 sweep varies
    frontend_steps: int = 0  # packets per agent of the unknown-start episodes (0: `steps`)

    @property
    def merge_steps(self) -> int:
        """Episode length of the front-end experiments (ablation, gestalt-weights)."""
        return self.frontend_steps or self.steps

    @classmethod
    def of(cls, cfg: GPCConfig, runs: int, quick: bool) -> EvalPlan:
        """`quick`: one short episode per sensor, one point of each sweep (CI smoke run)."""
        e = cfg.eval
        if quick:
            return cls(
                1, e.quick_agents, e.quick_steps, ["indoor"], list(e.sensors), [1.0], [1], ["Q"]
            )  # frontend_steps 0: the quick front-end episodes are quick_steps long too
        grid = [round(0.1 * i, 1) for i in range(11)]
        return cls(
            runs,
            e.agents,
            e.steps,
            list(e.worlds),
            list(e.sensors),
            grid,
            list(range(5)),
            ["Q", "R", "S"],
            e.frontend_steps,
        )


@dataclass
class Curve:
    """One line of a sweep figure: RMSE (mean, std) per parameter value."""

    method: str
    parameter: str
    values: list[float]
    rmse_mean: list[float | None]
    rmse_std: list[float | None]
    status: str = "ok"
    extra: dict[str, list[float | None]] = field(default_factory=dict)  # metric -> mean per value


@dataclass
class ExperimentResult:
    name: str
    plan: EvalPlan
    summaries: dict[tuple[str, str], MethodSummary] = field(default_factory=dict)
    tables: dict[str, str] = field(default_factory=dict)  # file stem -> Markdown
    curves: list[Curve] = field(default_factory=list)
    trajectories: dict[str, dict[str, dict[str, Trajectory]]] = field(default_factory=dict)
    truth: dict[str, dict[str, Trajectory]] = field(default_factory=dict)  # episode -> agents
    notes: list[str] = field(default_factory=list)
    wall_s: float | None = None  # time the experiment took, set by iter_experiments
    plot_trajectories: bool = False  # Fig. 2: truth against the estimates, one PNG per episode

    def metrics_json(self) -> dict[str, Any]:
        return {
            "experiment": self.name,
            "plan": self.plan.__dict__,
            "methods": [s.to_json() for s in self.summaries.values()],
            "curves": [c.__dict__ for c in self.curves],
            "notes": self.notes,
            "wall_s": self.wall_s,
        }


def comparison(
    cfg: GPCConfig,
    plan: EvalPlan,
    methods: list[str],
    known_start: str = "all",
    steps: int | None = None,
    name: str = "comparison",
) -> ExperimentResult:
    """Every method on the same episodes: the summaries, each estimate and the truth (TUM)."""
    eps = episodes(cfg, plan.runs, plan.sensors, plan.worlds, known_start)
    summaries, kept = run_methods(
        methods, eps, cfg, agents=plan.agents, steps=steps or plan.steps, keep=lambda e: True
    )
    res = ExperimentResult(name, plan, summaries)
    _keep_trajectories(res, kept)
    return res


def _keep_trajectories(res: ExperimentResult, kept: list[EpisodeScore]) -> None:
    """Each kept score's estimates, and its episode's truth, into `res` (written as TUM)."""
    for s in kept:
        res.trajectories.setdefault(s.episode.label, {})[s.method] = s.estimates
        res.truth[s.episode.label] = s.truth


def table1_methods() -> list[str]:
    return [*PAPER_NAMES.values(), *FIELD_BASELINES, GPC]


def accuracy_and_efficiency(cfg: GPCConfig, plan: EvalPlan, name: str) -> ExperimentResult:
    """Tables 1 and 2 share their episodes: one run of every method, both tables."""
    from gpc_server.evaluation import tables

    res = comparison(cfg, plan, table1_methods(), name=name)
    res.tables["table1"] = tables.accuracy_table(res.summaries, table1_methods(), plan.sensors)
    res.tables["table2"] = tables.efficiency_table(res.summaries, table1_methods(), plan.sensors)
    return res


def ablation(cfg: GPCConfig, plan: EvalPlan) -> ExperimentResult:
    from gpc_server.evaluation import tables

    methods = [GPC, *ABLATIONS, *MERGING_BASELINES]
    start = cfg.eval.frontend_known_start
    steps = plan.merge_steps
    res = comparison(cfg, plan, methods, start, steps, name="ablation")
    res.tables["table3"] = tables.accuracy_table(res.summaries, methods, plan.sensors)
    res.tables["table3_merging"] = tables.merging_table(res.summaries, methods, plan.sensors)
    res.tables["table4"] = tables.efficiency_table(res.summaries, methods, plan.sensors)
    res.notes.append(
        f"sim.known_start={start} (eval.frontend_known_start), {steps} packets per agent"
        " (eval.frontend_steps): RMSE and NEES over merged agents only; merged_frac,"
        " merged_unknown_frac, merge_time_s and rmse_all_m (own-frame estimates read as world"
        " poses) in table3_merging; the iSAM2 field baselines are reference rows (they merge"
        " frames by range alignment, odom-range-icp also by Scan Context + ICP)"
    )
    return res


def _sweep_point(
    cfg: GPCConfig,
    plan: EvalPlan,
    method: str,
    transform: Any = None,
    known_start: str = "all",
    factory: Any = None,
    steps: int | None = None,
) -> MethodSummary:
    eps = episodes(cfg, plan.runs, plan.sensors[:1], plan.worlds[:1], known_start)
    s, _ = run_methods(
        [method],
        eps,
        cfg,
        agents=plan.agents,
        steps=steps or plan.steps,
        transform=transform,
        factories={method: factory} if factory is not None else None,
    )
    return s[(method, plan.sensors[0])]


def _curve(method: str, parameter: str, grid: list[float], points: list[MethodSummary]) -> Curve:
    status = next((p.status for p in points if p.status != "ok"), "ok")
    return Curve(
        method,
        parameter,
        grid,
        [p.mean.get("rmse_m") for p in points],
        [p.std.get("rmse_m") for p in points],
        status,
        {
            k: [p.mean.get(k) for p in points]
            for k in ("merged_frac", "merged_unknown_frac", "merge_time_s", "rmse_all_m")
        },
    )


def gestalt_weights(cfg: GPCConfig, plan: EvalPlan) -> ExperimentResult:
    from gpc_server.evaluation import tables
    from gpc_server.methods.ablations import fixed_gestalt_weights

    res = ExperimentResult("gestalt-weights", plan)
    start = cfg.eval.frontend_known_start
    factory = fixed_gestalt_weights if GPC in METHODS else None
    done: dict[tuple[float, ...], MethodSummary] = {}  # all-0.2 is a point of every curve
    for i in plan.alphas:
        points = []
        for v in plan.grid:
            alpha = tuple(v if k == i else 0.2 for k in range(5))
            if alpha not in done:
                model = cfg.model.model_copy(update={"alpha_init": alpha})
                c = cfg.model_copy(update={"model": model})
                done[alpha] = _sweep_point(
                    c, plan, GPC, known_start=start, factory=factory, steps=plan.merge_steps
                )
            points.append(done[alpha])
            if GPC not in METHODS:
                break
        res.curves.append(_curve(GPC, f"alpha_{i + 1}", plan.grid, points))
    res.tables["fig3_gestalt_weights"] = tables.curve_table(res.curves)
    res.tables["fig3_merged_frac"] = tables.curve_table(res.curves, "merged_frac")
    res.tables["fig3_merge_time"] = tables.curve_table(res.curves, "merge_time_s")
    res.tables["fig3_rmse_all"] = tables.curve_table(res.curves, "rmse_all_m")
    res.notes.append("alpha set at inference in the shipped weights (`fixed_gestalt_weights`)")
    res.notes.append(
        f"sim.known_start={start} (eval.frontend_known_start), {plan.merge_steps} packets per"
        " agent (eval.frontend_steps); fig3_gestalt_weights: RMSE over merged agents,"
        " fig3_merge_time: mean time to merge (s) of the merged unknown-frame agents,"
        " fig3_rmse_all: every agent, own-frame estimates read as world poses"
    )
    return res


def scale_noise(run: RunLog, *, q: float, r: float, s: float) -> RunLog:
    """The run with the agents' declared sigmas scaled (estimators read them from the specs)."""

    def spec(a: AgentSpec) -> AgentSpec:
        on = a.odometry_noise
        noise = on.model_copy(update={k: getattr(on, k) * q for k in type(on).model_fields})
        sensor = a.sensor
        if isinstance(sensor, RadioParams):
            sensor = sensor.model_copy(update={"shadowing_sigma_db": sensor.shadowing_sigma_db * r})
        elif isinstance(sensor, Lidar2DParams):
            sensor = sensor.model_copy(update={"range_sigma_m": sensor.range_sigma_m * r})
        return a.model_copy(
            update={"odometry_noise": noise, "sensor": sensor, "range_sigma_m": a.range_sigma_m * s}
        )

    header = run.header.model_copy(update={"agents": [spec(a) for a in run.header.agents]})
    return RunLog(header=header, packets=run.packets, truth=run.truth)


def estimator_params(cfg: GPCConfig, plan: EvalPlan) -> ExperimentResult:
    from gpc_server.evaluation import tables

    res = ExperimentResult("estimator-params", plan)
    grid = [v for v in plan.grid if v > 0]
    for method in [GPC, *STRONGEST]:
        for name in plan.params:
            points = []
            for v in grid:
                k = {p: (v if p == name else 0.5) / 0.5 for p in ("Q", "R", "S")}

                def transform(run: RunLog, k: dict[str, float] = k) -> RunLog:
                    return scale_noise(run, q=k["Q"], r=k["R"], s=k["S"])

                points.append(_sweep_point(cfg, plan, method, transform))
                if method not in METHODS:
                    break
            res.curves.append(_curve(method, name, grid, points))
    res.tables["fig4_estimator_params"] = tables.curve_table(res.curves)
    return res


def qualitative(cfg: GPCConfig, plan: EvalPlan) -> ExperimentResult:
    res = ExperimentResult("qualitative", plan, plot_trajectories=True)
    methods = [GPC, *STRONGEST]
    eps = [Episode(w, plan.sensors[0], 0) for w in plan.worlds]
    res.summaries, kept = run_methods(
        methods, eps, cfg, agents=plan.agents, steps=plan.steps, keep=lambda e: True
    )
    _keep_trajectories(res, kept)
    res.notes += [f"{m}: {res.summaries[(m, plan.sensors[0])].status}" for m in methods]
    return res


def iter_experiments(
    name: str, cfg: GPCConfig, runs: int, quick: bool, grid: list[float] | None = None
) -> Iterator[ExperimentResult]:
    """One experiment by name, or all of them (`all`: tables 1 and 2 from one set of runs),
    each yielded as soon as it is done (so a long `gpc eval all` saves as it goes), with its
    wall time. `grid` replaces the sweeps' values (0, 0.1, ..., 1; Fig. 4 skips 0)."""
    plan = EvalPlan.of(cfg, runs, quick)
    if grid is not None:
        plan = dataclasses.replace(plan, grid=sorted(grid))
    fn = {
        "ablation": ablation,
        "gestalt-weights": gestalt_weights,
        "estimator-params": estimator_params,
        "qualitative": qualitative,
    }
    if name == "all":
        todo = [("tables1-2", None), *((n, fn[n]) for n in EXPERIMENTS[2:])]
    elif name in ("table1", "table2"):
        todo = [(name, None)]
    else:
        todo = [(name, fn[name])]
    for label, f in todo:
        t0 = time.perf_counter()
        res = accuracy_and_efficiency(cfg, plan, label) if f is None else f(cfg, plan)
        res.wall_s = time.perf_counter() - t0
        yield res


def run_experiment(
    name: str, cfg: GPCConfig, runs: int, quick: bool, grid: list[float] | None = None
) -> list[ExperimentResult]:
    """`iter_experiments`, collected."""
    return list(iter_experiments(name, cfg, runs, quick, grid))


__all__ = ["EXPERIMENTS", "ExperimentResult", "iter_experiments", "run_experiment"]
