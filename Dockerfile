# DeepSim service image: the inference service only (onnxruntime, NumPy, image libraries, FastAPI,
# Celery client/worker); no torch. The same image runs as API (`serve`, default) or as a Celery
# worker (`worker`) in the scaled set-up.
FROM python:3.11-slim-bookworm AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY service ./service
# the shipped models travel inside the wheel (the deepsim_models package); `deepsim serve` and
# `deepsim worker` check them against their cards' SHA-256 at start (`deepsim models` lists them)
COPY models/__init__.py models/*.onnx models/*.card.json ./models/
# the pinned, hashed dependency set first (requirements/service.lock, `make lock`), then the
# project itself without resolving anything again: the image is reproducible
COPY requirements/service.lock ./requirements/
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install --require-hashes -r requirements/service.lock \
    && /opt/venv/bin/pip install --no-deps '.[scale]'

FROM python:3.11-slim-bookworm
RUN apt-get update \
    && apt-get install -y --no-install-recommends tini libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --user-group --home-dir /data --shell /usr/sbin/nologin deepsim \
    && mkdir -p /data && chown deepsim:deepsim /data
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    DEEPSIM_HOST=0.0.0.0 \
    DEEPSIM_PORT=8000 \
    DEEPSIM_DATA_DIR=/data \
    TMPDIR=/data/tmp \
    NUMBA_CACHE_DIR=/opt/numba-cache
# the numba kernels compiled once, here, into their disk cache (libgomp: OpenMP, the threadsafe
# layer the two views' threads need); no request pays a compilation
RUN deepsim warmup && chown -R deepsim:deepsim /opt/numba-cache
VOLUME ["/data"]
USER deepsim
WORKDIR /data
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('DEEPSIM_PORT', '8000'), timeout=4).status == 200 else 1)"]
# tini is PID 1: it forwards SIGTERM (uvicorn then drains running jobs for DEEPSIM_SHUTDOWN_GRACE_S) and reaps workers
STOPSIGNAL SIGTERM
ENTRYPOINT ["tini", "--", "deepsim"]
CMD ["serve"]
