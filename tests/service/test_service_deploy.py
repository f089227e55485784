"""The image's entrypoint, run outside Docker as CI does: serve, answer /readyz, stop."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from api.server import free_port

REPO = Path(__file__).resolve().parents[2]


def test_the_entrypoint_check_serves_and_answers_readyz() -> None:
    env = {
        **os.environ,
        "VENV": str(Path(sys.executable).parent.parent),
        "GPC_PORT": str(free_port()),
    }
    proc = subprocess.run(
        ["sh", "deploy/entrypoint.sh", "check"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    assert "/readyz answered 200" in proc.stdout
