"""Markdown tables laid out like the paper's: mean +- std over the Monte-Carlo episodes."""

from __future__ import annotations

from gpc_server.evaluation.runner import MethodSummary, anova_p

REFERENCE = "gpc"


def _label(method: str) -> str:
    from gpc_server.evaluation.experiments import LABELS

    return LABELS.get(method, method)


def _pm(s: MethodSummary, key: str, scale: float = 1.0, nd: int = 3) -> str:
    m, sd = s.mean.get(key), s.std.get(key)
    if m is None:
        return "-"
    return f"{m * scale:.{nd}f} ± {(sd or 0.0) * scale:.{nd}f}"


def _p(p: float | None) -> str:
    return "-" if p is None else (f"{p:.3g}" + (" *" if p < 0.05 else ""))


def accuracy_table(
    summaries: dict[tuple[str, str], MethodSummary], methods: list[str], sensors: list[str]
) -> str:
    """Table 1 / 3: Sensor | Method | RMSE (m) | NEES (paper, /3) | ANEES (3-DoF) | p vs GPC."""
    lines = [
        "| Sensor | Method | RMSE (m) | NEES (paper: ANEES / 3) | ANEES (3-DoF, consistent = 3) "
        "| in chi2(3) 95 % | ANOVA p vs GPC (RMSE) | ANOVA p vs GPC (NEES) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for sensor in sensors:
        ref = summaries.get((REFERENCE, sensor))
        for method in methods:
            s = summaries[(method, sensor)]
            name = f"**{_label(method)}**" if method == REFERENCE else _label(method)
            if s.status != "ok":
                lines.append(f"| {sensor} | {name} | {s.status} | | | | | |")
                continue
            p_r = anova_p(ref, s) if ref is not None else None
            p_n = anova_p(ref, s, "anees") if ref is not None else None
            lines.append(
                f"| {sensor} | {name} | {_pm(s, 'rmse_m')} | {_pm(s, 'nees_paper')} | "
                f"{_pm(s, 'anees', nd=2)} | {_pm(s, 'inside_7815_frac', nd=2)} | {_p(p_r)} | "
                f"{_p(p_n)} |"
            )
    return "\n".join(lines) + "\n"


def efficiency_table(
    summaries: dict[tuple[str, str], MethodSummary], methods: list[str], sensors: list[str]
) -> str:
    """Table 2 / 4: Method | Sensor | Average time (s) | Average communication (MB per agent)."""
    lines = [
        "| Method | Sensor | Average time per episode (s) | Average communication per agent (MB) |",
        "|---|---|---|---|",
    ]
    for method in methods:
        for sensor in sensors:
            s = summaries[(method, sensor)]
            if s.status != "ok":
                lines.append(f"| {_label(method)} | {sensor} | {s.status} | |")
                continue
            lines.append(
                f"| {_label(method)} | {sensor} | {_pm(s, 'time_s')} | "
                f"{_pm(s, 'comm_mb_per_agent', nd=4)} |"
            )
    return "\n".join(lines) + "\n"


def merging_table(
    summaries: dict[tuple[str, str], MethodSummary], methods: list[str], sensors: list[str]
) -> str:
    """Unknown start frames: how much of the fleet each method merged into the world frame."""
    lines = [
        "| Sensor | Method | Merged fraction (fleet) | Unknown-frame agents merged "
        "| Mean time to merge (s) | RMSE merged agents (m) | RMSE all agents, "
        "own frame read as world (m) | ANOVA p vs GPC (all-agents RMSE) | Front-end searches "
        "| Relative poses emitted |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sensor in sensors:
        ref = summaries.get((REFERENCE, sensor))
        for method in methods:
            s = summaries[(method, sensor)]
            name = f"**{_label(method)}**" if method == REFERENCE else _label(method)
            if s.status != "ok":
                lines.append(f"| {sensor} | {name} | {s.status} | | | | | | | |")
                continue
            p = anova_p(ref, s, "rmse_all_m") if ref is not None else None
            lines.append(
                f"| {sensor} | {name} | {_pm(s, 'merged_frac', nd=2)} | "
                f"{_pm(s, 'merged_unknown_frac', nd=2)} | {_merge_time(s)} | {_pm(s, 'rmse_m')} | "
                f"{_pm(s, 'rmse_all_m')} | {_p(p)} | {_pm(s, 'frontend_calibrations', nd=1)} | "
                f"{_pm(s, 'frontend_emitted', nd=1)} |"
            )
    return "\n".join(lines) + "\n"


def _merge_time(s: MethodSummary) -> str:
    """Mean +- std over the episodes where anything merged, and in how many of them."""
    times = [v for v in s.per_episode.get("merge_time_s", []) if v is not None]
    if not times:
        return "-"
    return f"{_pm(s, 'merge_time_s', nd=1)} ({len(times)}/{s.n_episodes} ep.)"


def curve_table(curves: list, metric: str = "rmse_m") -> str:
    """Sweep figures as a table: method, parameter, then the metric's mean per value (default
    RMSE in m; `merged_frac`, `merged_unknown_frac`, `merge_time_s` or `rmse_all_m` from the
    curves' extras)."""
    if not curves:
        return ""
    values = curves[0].values
    head = "| Method | Parameter | " + " | ".join(f"{v:g}" for v in values) + " |"
    lines = [head, "|---|---|" + "---|" * len(values)]
    for c in curves:
        if c.status != "ok":
            lines.append(
                f"| {_label(c.method)} | {c.parameter} | {c.status} |" + " |" * (len(values) - 1)
            )
            continue
        means = c.rmse_mean if metric == "rmse_m" else c.extra.get(metric, [])
        cells = ["-" if m is None else f"{m:.3f}" for m in means]
        lines.append(f"| {_label(c.method)} | {c.parameter} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
