"""The config tree: defaults, YAML file, GPC_ environment overrides, validation."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from pydantic import ValidationError

from api.errors import InputError
from gpc_server.config import GPCConfig, dump_config, load_config


def test_defaults_have_every_section() -> None:
    cfg = GPCConfig()
    assert {"sim", "graph", "model", "frontend", "server", "eval", "data_dir"} <= set(
        cfg.model_dump()
    )
    assert cfg.data_dir == Path("../shared/data")


def test_env_overrides_nested_fields(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GPC_SIM__AGENTS", "9")
    monkeypatch.setenv("GPC_DATA_DIR", "/tmp/data")
    cfg = load_config()
    assert cfg.sim.agents == 9
    assert cfg.data_dir == Path("/tmp/data")


def test_front_end_settings_come_from_the_tree(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The front-end's stages read the `frontend` section: from the environment and a YAML
    file like every other section, and a misspelt key is refused, not ignored."""
    from gpc_server.frontend.pipeline import GPCFrontEnd

    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump({"frontend": {"top_k": 3, "verify": {"min_support": 5}}}))
    monkeypatch.setenv("GPC_FRONTEND__VERIFY__MIN_SUPPORT", "4")
    cfg = load_config(f)
    front_end = GPCFrontEnd(cfg)
    assert front_end.settings.top_k == 3
    assert front_end.evidence.settings.min_support == 4  # the environment beats the file
    with pytest.raises(ValidationError, match="min_suport"):
        GPCConfig(frontend={"verify": {"min_suport": 4}})
    with pytest.raises(ValidationError, match="frozen"):
        cfg.frontend.top_k = 1  # type: ignore[misc]


def test_yaml_file_is_read_and_env_beats_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump({"sim": {"agents": 4, "world": "outdoor"}}))
    assert load_config(f).sim.agents == 4
    monkeypatch.setenv("GPC_SIM__AGENTS", "5")
    cfg = load_config(f)
    assert cfg.sim.agents == 5
    assert cfg.sim.world == "outdoor"


def test_dump_is_loadable_yaml_of_the_same_config(tmp_path: Path) -> None:
    cfg = load_config(sim={"agents": 3})
    f = tmp_path / "dump.yaml"
    f.write_text(dump_config(cfg))
    assert load_config(f) == cfg


def test_unknown_key_and_bad_value_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="agnets"):
        GPCConfig(sim={"agnets": 3})
    with pytest.raises(ValidationError, match="world"):
        GPCConfig(sim={"world": "moon"})
    with pytest.raises(InputError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
