"""`gpc eval`: the experiments of the paper's sect. 5 on simulated episodes.

`experiments.run_experiment` computes `ExperimentResult`s; `report.save_experiment` writes them.
"""

from gpc_server.evaluation.experiments import (
    EXPERIMENTS,
    ExperimentResult,
    iter_experiments,
    run_experiment,
)
from gpc_server.evaluation.report import save_experiment

__all__ = [
    "EXPERIMENTS",
    "ExperimentResult",
    "iter_experiments",
    "run_experiment",
    "save_experiment",
]
