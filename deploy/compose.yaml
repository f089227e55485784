# One GPC service with its SQLite store on a named volume.
#   GPC_ADMIN_TOKEN=$(openssl rand -hex 24) docker compose -f deploy/compose.yaml up -d
# Scale out by running more services, each owning a disjoint set of fleets (deploy/README.md).
services:
  gpc:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: gpc:latest
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - gpc-store:/data
    environment:
      GPC_SERVER__STORE_DIR: /data
      # creates fleets (POST /v1/fleets) and runs /v1/batch; keep it out of the image
      GPC_SERVER__ADMIN_TOKEN: ${GPC_ADMIN_TOKEN:?set GPC_ADMIN_TOKEN to the admin token}
      GPC_LOG_LEVEL: info
    restart: unless-stopped
    stop_grace_period: 10s

volumes:
  gpc-store:
