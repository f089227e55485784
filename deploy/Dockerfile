# GPC service image: CPU torch, non-root, one uvicorn worker, store on a volume.
# Build from the repo root:  docker build -f deploy/Dockerfile -t gpc .
# The install and start steps are deploy/entrypoint.sh, the same script CI runs without Docker.
FROM python:3.11-slim

# the system packages open3d needs (as `make system-deps`)
RUN apt-get update -qq \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
       libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 gpc \
    && mkdir -p /data /app && chown gpc:gpc /data /app
WORKDIR /app
COPY --chown=gpc:gpc . /app
USER gpc

ENV VENV=/app/.venv GPC_HOST=0.0.0.0 GPC_PORT=8000 GPC_SERVER__STORE_DIR=/data \
    PYTHONUNBUFFERED=1
RUN sh deploy/entrypoint.sh install

VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
    CMD ["/app/.venv/bin/python", "-c", "import httpx,sys; sys.exit(httpx.get('http://127.0.0.1:8000/readyz').status_code != 200)"]
ENTRYPOINT ["sh", "deploy/entrypoint.sh"]
CMD ["serve"]
