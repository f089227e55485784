"""The one dataset registry: every source of runs behind one name -> loader dict.

A name is `PREFIX` or `PREFIX:ARG`. Each loader returns a `RunLog`, so replay, evaluation and
tests treat the simulator, real datasets and logged service runs alike.

- `sim` / `sim:KEY=VALUE,...`: the fleet simulator with `cfg.sim`, overridden by the pairs,
  e.g. `sim:world=outdoor,agents=4,seed=3`.
- `gpclog:PATH`: a run log file (what `gpc sim --out` and the service write).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from api.errors import DatasetError
from gpc_server.config import GPCConfig
from gpc_server.datasets.carmen import load_carmen
from gpc_server.datasets.cora import load_cora
from gpc_server.datasets.g2o import load_g2o_run
from gpc_server.datasets.mrclam import load_mrclam
from gpc_server.datasets.murp import load_murp
from gpc_server.runlog import RunLog, read_run_log

Loader = Callable[[str, GPCConfig], RunLog]


def load_sim(arg: str, cfg: GPCConfig) -> RunLog:
    from gpc_server.sim import simulate

    overrides: dict[str, str] = {}
    for pair in filter(None, arg.split(",")):
        key, sep, value = pair.partition("=")
        if not sep:
            raise DatasetError(f"sim option {pair!r} is not KEY=VALUE, e.g. sim:world=outdoor")
        overrides[key.strip()] = value.strip()
    try:
        sim_cfg = cfg.sim.model_validate({**cfg.sim.model_dump(), **overrides})
    except ValueError as exc:
        raise DatasetError(f"bad sim options {arg!r}: {exc}") from exc
    return simulate(sim_cfg)


def load_gpclog(arg: str, cfg: GPCConfig) -> RunLog:
    path = Path(arg)
    if not path.is_file():
        raise DatasetError(f"run log {path} does not exist")
    return read_run_log(path)


DATASETS: dict[str, Loader] = {
    "sim": load_sim,
    "gpclog": load_gpclog,
    "mrclam": load_mrclam,
    "cora": load_cora,
    "murp": load_murp,
    "g2o": load_g2o_run,
    "carmen": load_carmen,
}


def load_dataset(name: str, cfg: GPCConfig) -> RunLog:
    """Load a run by registry name (see the module docstring for the forms)."""
    prefix, _, arg = name.partition(":")
    if prefix not in DATASETS:
        raise DatasetError(
            f"unknown dataset {name!r}: the registry has {', '.join(sorted(DATASETS))}"
        )
    return DATASETS[prefix](arg, cfg)
