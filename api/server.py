"""Running the app: blocking `serve`, an in-process `ServerThread` (demo, tests) and a
`ServerProcess` subprocess that can be SIGKILLed (crash tests, benchmarks). 127.0.0.1 only
where a port is picked here. Both know the server's admin token (`.admin_token`): the one
configured, else a fresh one they hand to the server."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import TracebackType

import httpx
import uvicorn
from pydantic import SecretStr

from api.app import create_app
from gpc_server.config import GPCConfig
from gpc_server.service.tokens import new_admin_token

LOCALHOST = "127.0.0.1"


def free_port() -> int:
    with socket.socket() as s:
        s.bind((LOCALHOST, 0))
        return int(s.getsockname()[1])


def with_admin_token(cfg: GPCConfig) -> tuple[GPCConfig, str]:
    """`cfg` with `server.admin_token` set (a fresh one if unset), and that token."""
    if cfg.server.admin_token is not None:
        return cfg, cfg.server.admin_token.get_secret_value()
    token = new_admin_token()
    server = cfg.server.model_copy(update={"admin_token": SecretStr(token)})
    return cfg.model_copy(update={"server": server}), token


def serve(cfg: GPCConfig, *, host: str, port: int, data_dir: Path, log_level: str = "info") -> None:
    """Serve until interrupted: one uvicorn worker, since the fleets live in this process.
    `cfg.server.admin_token` must be set (`with_admin_token`)."""
    app = create_app(cfg, data_dir=data_dir)
    uvicorn.run(app, host=host, port=port, workers=1, log_level=log_level, access_log=False)


def wait_ready(
    url: str,
    *,
    timeout_s: float = 60.0,
    proc: subprocess.Popen[bytes] | None = None,
    path: str = "/readyz",
) -> None:
    """Poll `path` until 200 (`/readyz`: every fleet rebuilt; `/healthz`: serving) or raise."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the server exited with {proc.returncode} before it was ready")
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(f"{url}{path}", timeout=2.0).status_code == 200:
                return
        time.sleep(0.05)
    raise TimeoutError(f"{url} was not ready within {timeout_s} s")


class ServerThread:
    """`with ServerThread(cfg, data_dir) as url:` an app on 127.0.0.1 in a daemon thread."""

    def __init__(self, cfg: GPCConfig, data_dir: Path, *, port: int | None = None) -> None:
        self.port = port or free_port()
        self.url = f"http://{LOCALHOST}:{self.port}"
        cfg, self.admin_token = with_admin_token(cfg)
        config = uvicorn.Config(
            create_app(cfg, data_dir=data_dir),
            host=LOCALHOST,
            port=self.port,
            log_level="warning",
            access_log=False,
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, name="gpc-uvicorn", daemon=True)

    def __enter__(self) -> str:
        self._thread.start()
        wait_ready(self.url)
        return self.url

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._server.should_exit = True
        self._thread.join(10.0)


class ServerProcess:
    """`gpc serve` as a subprocess on 127.0.0.1 that `kill()` ends with SIGKILL."""

    def __init__(
        self, data_dir: Path, *, port: int | None = None, env: dict[str, str] | None = None
    ):
        self.data_dir, self.port = Path(data_dir), port or free_port()
        self.url = f"http://{LOCALHOST}:{self.port}"
        self._env = {**os.environ, **(env or {})}
        self.admin_token = self._env.setdefault("GPC_SERVER__ADMIN_TOKEN", new_admin_token())
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = self.data_dir / "server.log"

    def start(self, *, timeout_s: float = 60.0, rebuilt: bool = True) -> None:
        """Start and wait for `/readyz` (or only `/healthz` with rebuilt=False: ingest is
        accepted while fleets rebuild)."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "gpc_server.cli", "serve", "--host", LOCALHOST]
        cmd += [
            "--port",
            str(self.port),
            "--data-dir",
            str(self.data_dir),
            "--log-level",
            "warning",
        ]
        with open(self.log_path, "ab") as logf:
            self.proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=self._env)
        path = "/readyz" if rebuilt else "/healthz"
        wait_ready(self.url, timeout_s=timeout_s, proc=self.proc, path=path)

    def kill(self) -> None:
        """SIGKILL: no shutdown hook runs, as in a crash."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10.0)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.kill()

    def __enter__(self) -> ServerProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
