# syntax=docker/dockerfile:1
# meshwave service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t meshwave .
#   docker run -e MESHWAVE_API_KEYS=change-me-please -p 8000:8000 -v meshwave-data:/data meshwave
# The server binds 0.0.0.0 inside the container, so it refuses to start without
# MESHWAVE_API_KEYS (comma-separated, each >= 8 characters).

ARG PYTHON_IMAGE=python:3.11-slim

# ---- build: the meshwave wheel and wheels of every dependency -------------------------------
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README* LICENSE* ./
COPY codec ./codec
COPY service ./service
RUN pip wheel --wheel-dir /wheels .

# ---- runtime: slim image, wheels only, non-root ---------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MESHWAVE_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/var/cache/meshwave/numba
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels meshwave \
 && groupadd --system --gid 10001 meshwave \
 && useradd --system --uid 10001 --gid meshwave --home-dir /data --no-create-home meshwave \
 && mkdir -p /data "$NUMBA_CACHE_DIR" \
 && chown meshwave:meshwave /data "$NUMBA_CACHE_DIR"
USER meshwave:meshwave
# compile the codec's numba kernels once, into the image (site-packages is read-only for the
# service user; without this every new worker process would compile them again)
RUN python -c "from codec.jit import warm_up; warm_up()"
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
ENTRYPOINT ["meshwave"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
