# A Dask scheduler, N single-threaded workers and the pointmill service, on one host.
#
#   docker compose -f deploy/docker-compose.yml up --build --scale worker=4
#   pointmill token ci --tokens-file deploy/tokens.json     # untracked; then restart the service (a bind-mounted
#                                                           # file keeps the old copy when the file is replaced)
#   POINTMILL_URL=http://127.0.0.1:8000 POINTMILL_TOKEN=... pointmill submit job.toml --wait
#
# LiDAR is read from ./data (mounted read-only at /data); mosaics are written to ./out
# (/out). Job files must name paths as the containers see them (/data/..., /out/...).
# The job store (SQLite) lives in the "state" volume, on local disk: keep it off NFS.
name: pointmill

x-image: &image
  image: pointmill:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile

services:
  scheduler:
    <<: *image
    command: ["dask", "scheduler", "--port", "8786", "--dashboard-address", ":8787"]
    ports:
      - "127.0.0.1:8787:8787"   # Dask dashboard
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8787/health')"]
      interval: 10s
      retries: 6

  worker:
    <<: *image
    command: ["dask", "worker", "tcp://scheduler:8786", "--nworkers", "1", "--nthreads", "1",
              "--memory-limit", "4GiB", "--name", "$${HOSTNAME}"]
    depends_on:
      scheduler:
        condition: service_healthy
    volumes:
      - ./data:/data:ro
      - ./out:/out
    deploy:
      replicas: 2
      resources:
        limits:
          memory: 5g

  service:
    <<: *image
    command: ["pointmill", "serve", "--config", "/etc/pointmill/service.toml", "--host", "0.0.0.0"]
    environment:
      POINTMILL_SCHEDULER: tcp://scheduler:8786
      POINTMILL_STORE: /var/lib/pointmill/service.sqlite
      POINTMILL_TOKENS_FILE: /etc/pointmill/tokens.json
      POINTMILL_INPUT_ROOTS: '["/data"]'    # read only under /data, write only under /out
      POINTMILL_OUTPUT_ROOTS: '["/out"]'
    depends_on:
      scheduler:
        condition: service_healthy
    ports:
      - "127.0.0.1:8000:8000"   # the pointmill API (/docs)
    volumes:
      - ./service.example.toml:/etc/pointmill/service.toml:ro
      - ./tokens.json:/etc/pointmill/tokens.json:ro
      - state:/var/lib/pointmill
      - ./data:/data:ro
      - ./out:/out
    # SIGTERM halts running jobs cleanly; they resume when the service starts again
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  state:
