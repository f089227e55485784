#!/usr/bin/env sh
# The one script behind both the Docker image and CI (which has no Docker engine):
#   deploy/entrypoint.sh install   the image's install steps, the same as `make install`
#   deploy/entrypoint.sh serve     the image's command: `gpc serve` on $GPC_HOST:$GPC_PORT
#   deploy/entrypoint.sh check     install, serve in the background, probe /readyz, stop
set -eu

VENV="${VENV:-.venv}"
GPC_HOST="${GPC_HOST:-0.0.0.0}"
GPC_PORT="${GPC_PORT:-8000}"
GPC_SERVER__STORE_DIR="${GPC_SERVER__STORE_DIR:-/data}"
export GPC_SERVER__STORE_DIR

install() {
    python3 -m venv "$VENV" 2>/dev/null || python3.11 -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
    # torch first, pinned: the CPU build from local disk, never a CUDA download
    "$VENV/bin/python" -m pip install -q torch==2.13.0
    "$VENV/bin/python" -m pip install -q "${GPC_INSTALL_TARGET:-.}"
    # compile the odometry kernels (numba) once now, into the install's cache, not on the first
    # request
    "$VENV/bin/python" -I -c "import graph.agent_state"  # -I: the installed copy, not ./graph
}

serve() {
    exec "$VENV/bin/gpc" serve --host "$GPC_HOST" --port "$GPC_PORT" \
        --data-dir "$GPC_SERVER__STORE_DIR" --log-level "${GPC_LOG_LEVEL:-info}"
}

check() {
    GPC_HOST=127.0.0.1
    GPC_SERVER__STORE_DIR="$(mktemp -d)"
    export GPC_SERVER__STORE_DIR
    [ -x "$VENV/bin/gpc" ] || install
    "$VENV/bin/gpc" serve --host 127.0.0.1 --port "$GPC_PORT" --data-dir "$GPC_SERVER__STORE_DIR" \
        --log-level warning &
    pid=$!
    ok=1
    for _ in $(seq 1 120); do
        if "$VENV/bin/python" -c "import httpx,sys; sys.exit(httpx.get('http://127.0.0.1:$GPC_PORT/readyz').status_code != 200)" 2>/dev/null; then
            ok=0
            break
        fi
        sleep 0.5
    done
    kill "$pid"
    wait "$pid" 2>/dev/null || true
    rm -rf "$GPC_SERVER__STORE_DIR"
    [ "$ok" = 0 ] && echo "entrypoint check: /readyz answered 200" || { echo "entrypoint check: not ready" >&2; exit 1; }
}

case "${1:-serve}" in
    install) install ;;
    serve) serve ;;
    check) check ;;
    *) echo "usage: $0 [install|serve|check]" >&2; exit 2 ;;
esac
