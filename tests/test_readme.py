"""Every shell snippet in the README runs, in a scratch folder, as a user would type it.

`make demo` and `make test` are the two setup commands: inside the test suite `make test` would
recurse, so `make demo` runs as `gpc demo` (what it calls after `make install`) and `make test`
is this very suite.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUBSTITUTE = {"make demo": "gpc demo --steps 100", "make test": None}


def _snippet_lines() -> list[str]:
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.S)
    lines = [line.strip() for block in blocks for line in block.splitlines() if line.strip()]
    assert lines, "the README has shell snippets"
    return lines


@pytest.mark.slow
def test_every_readme_snippet_runs(tmp_path: Path) -> None:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    # snippets run in a scratch folder: point them at the data directory beside the repo
    env.setdefault("GPC_DATA_DIR", str(REPO.parent / "shared" / "data"))
    for line in _snippet_lines():
        cmd = SUBSTITUTE.get(line, line)
        if cmd is None:
            continue
        proc = subprocess.run(
            cmd, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
        )
        assert proc.returncode == 0, f"README snippet failed: {line}\n{proc.stderr}"


def test_the_quick_start_is_exactly_two_commands() -> None:
    text = (REPO / "README.md").read_text()
    quick = text.split("## Quick start", 1)[1].split("##", 1)[0]
    block = re.findall(r"```bash\n(.*?)```", quick, flags=re.S)[0]
    assert block.split() == ["make", "demo", "make", "test"]
