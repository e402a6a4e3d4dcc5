# DeepSim with Docker Compose. The image is the Dockerfile here (no torch; models baked in).
#
#   single machine (local backend: SQLite + worker processes in the one container):
#       docker compose --profile single up -d
#   scaled (Redis + API replicas + Celery workers sharing one volume):
#       docker compose --profile scaled up -d --scale api=2 --scale worker=4
#
# Every container mounts the shared volume at the same path (/data): job inputs and results are
# files there. Across machines, use a network filesystem mounted at /data on each host.
x-deepsim: &deepsim
  build: .
  image: deepsim:0.1.0
  volumes: ["deepsim-data:/data"]
  stop_grace_period: 90s          # SIGTERM drains running matches (DEEPSIM_SHUTDOWN_GRACE_S)
  restart: unless-stopped

x-celery-env: &celery-env
  DEEPSIM_BACKEND: celery
  DEEPSIM_REDIS_URL: redis://redis:6379/0
  DEEPSIM_JOB_TIME_LIMIT_S: "10800"      # 3 h; the visibility timeout defaults to this + 10 min

services:
  deepsim:
    <<: *deepsim
    profiles: ["single"]
    ports: ["8000:8000"]
    environment:
      DEEPSIM_CPU_BUDGET: "4"
      DEEPSIM_SHUTDOWN_GRACE_S: "60"

  redis:
    image: redis:7-bookworm
    profiles: ["scaled"]
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]   # queue and job state survive a restart
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 10s
    restart: unless-stopped

  api:
    <<: *deepsim
    profiles: ["scaled"]
    ports: ["8000-8009:8000"]
    environment:
      <<: *celery-env
    depends_on:
      redis: {condition: service_healthy}

  worker:
    <<: *deepsim
    profiles: ["scaled"]
    command: ["worker", "--name", "deepsim@%h"]
    environment:
      <<: *celery-env
      DEEPSIM_CPU_BUDGET: "4"
      DEEPSIM_WORKERS: "2"
    healthcheck:
      test: ["CMD-SHELL", "celery -A service.jobs.celery_app:app inspect ping -d deepsim@$$HOSTNAME --timeout 5"]
      interval: 30s
      timeout: 10s
      start_period: 60s
    depends_on:
      redis: {condition: service_healthy}

volumes:
  deepsim-data:
  redis-data:
