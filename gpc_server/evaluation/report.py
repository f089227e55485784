"""Write an `ExperimentResult` as a self-describing folder: config.yaml, metrics.json,
<table>.md, PNG figures (matplotlib, Agg) and TUM trajectories."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from gpc_server.config import GPCConfig, dump_config
from gpc_server.evaluation.experiments import LABELS, ExperimentResult
from gpc_server.trajectory import write_tum

_log = logging.getLogger(__name__)


def save_experiment(res: ExperimentResult, out_dir: str | Path, cfg: GPCConfig) -> Path:
    out = Path(out_dir) / res.name
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(dump_config(cfg))
    (out / "metrics.json").write_text(json.dumps(res.metrics_json(), indent=2) + "\n")
    for stem, md in res.tables.items():
        (out / f"{stem}.md").write_text(md)
    if res.curves:
        _plot_curves(res, out / f"{res.name}.png")
    elif res.plot_trajectories:
        _plot_qualitative(res, out)
    elif res.summaries:
        _plot_summaries(res, out / f"{res.name}.png")
    for episode, by_method in res.trajectories.items():
        folder = out / "trajectories" / episode.replace("/", "_")
        for method, agents in by_method.items():
            (folder / method).mkdir(parents=True, exist_ok=True)
            for agent, traj in agents.items():
                write_tum(folder / method / f"{agent}.tum", traj)
        for agent, traj in res.truth.get(episode, {}).items():
            (folder / "truth").mkdir(parents=True, exist_ok=True)
            write_tum(folder / "truth" / f"{agent}.tum", traj)
    _log.info("wrote %s", out)
    return out


def _plot_curves(res: ExperimentResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params = sorted({c.parameter for c in res.curves})
    fig, axes = plt.subplots(1, len(params), figsize=(3.2 * len(params), 3.0), squeeze=False)
    for ax, param in zip(axes[0], params, strict=True):
        for c in (c for c in res.curves if c.parameter == param):
            pts = [(v, m) for v, m in zip(c.values, c.rmse_mean, strict=False) if m is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), marker="o", label=LABELS.get(c.method, c.method))
        ax.set_xlabel(param)
        ax.set_ylabel("RMSE (m)")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "not available", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_summaries(res: ExperimentResult, path: Path) -> None:
    """RMSE mean +- std of every method that ran, one panel per sensor (Tables 1 and 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sensors = sorted({s.sensor for s in res.summaries.values()})
    fig, axes = plt.subplots(1, len(sensors), figsize=(5.0 * len(sensors), 4.0), squeeze=False)
    for ax, sensor in zip(axes[0], sensors, strict=True):
        rows = [
            s
            for s in res.summaries.values()
            if s.sensor == sensor and s.status == "ok" and s.mean.get("rmse_m") is not None
        ]
        names = [LABELS.get(s.method, s.method) for s in rows]
        ax.barh(
            names,
            [s.mean["rmse_m"] for s in rows],
            xerr=[s.std.get("rmse_m") or 0.0 for s in rows],
            color="tab:blue",
        )
        ax.invert_yaxis()
        ax.set_xlabel("RMSE (m), mean +- std over episodes")
        ax.set_title(f"{res.name}: {sensor}", fontsize=9)
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_qualitative(res: ExperimentResult, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for episode, truth in res.truth.items():
        fig, ax = plt.subplots(figsize=(5, 5))
        for gt in truth.values():
            ax.plot(gt.xyt[:, 0], gt.xyt[:, 1], color="green", lw=1)
            ax.plot(*gt.xyt[-1, :2], "o", color="green", mfc="none")
        palette = ["tab:blue", "tab:red", "tab:purple", "tab:orange", "tab:brown"]  # no green
        for i, (method, agents) in enumerate(res.trajectories.get(episode, {}).items()):
            label, color = LABELS.get(method, method), palette[i % len(palette)]
            for k, traj in enumerate(agents.values()):  # one colour per method, not per agent
                ax.plot(
                    traj.xyt[:, 0],
                    traj.xyt[:, 1],
                    lw=0.8,
                    color=color,
                    label=label if k == 0 else None,
                )
                ax.plot(*traj.xyt[-1, :2], "^", color=color)
        ax.set_title(f"{episode} (green: ground truth)", fontsize=9)
        ax.set_aspect("equal")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3)
        fig.tight_layout()
        fig.savefig(out / f"fig2_{episode.replace('/', '_')}.png", dpi=120)
        plt.close(fig)
