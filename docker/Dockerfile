# meshwave service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t meshwave .
#   docker run -e MESHWAVE_API_KEYS=change-me-please -p 8000:8000 -v meshwave-data:/data meshwave
# The server binds 0.0.0.0 inside the container, so it refuses to start without
# MESHWAVE_API_KEYS (comma-separated, each >= 8 characters). It listens on MESHWAVE_PORT
# (default 8000), which the HEALTHCHECK probes too. Dependencies are installed at the versions
# of constraints.txt (the set CI tests); CI builds and runs this image with docker/smoke.sh.

ARG PYTHON_IMAGE=python:3.11-slim

# ---- build: a virtualenv with meshwave and its pinned dependencies --------------------------
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/meshwave
WORKDIR /src
# the dependencies first: this layer is reused until pyproject.toml or constraints.txt change
COPY pyproject.toml constraints.txt ./
# MESHWAVE_EXTRAS: optional extras to install too, e.g. "s3,postgres,queue" (compose's scale-out
# profile); their dependencies are pinned in constraints.txt like the others
ARG MESHWAVE_EXTRAS=""
RUN MESHWAVE_EXTRAS="$MESHWAVE_EXTRAS" python -c "import os, tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; extras = [e for e in os.environ['MESHWAVE_EXTRAS'].split(',') if e]; print('\n'.join(p['dependencies'] + [d for e in extras for d in p['optional-dependencies'][e]]))" > requirements.txt \
 && /opt/meshwave/bin/pip install -c constraints.txt -r requirements.txt
COPY README.md ./
COPY codec ./codec
COPY service ./service
COPY web ./web
RUN /opt/meshwave/bin/pip install --no-deps . \
 && /opt/meshwave/bin/pip check

# ---- runtime: the virtualenv only, non-root, the kernels compiled in ------------------------
FROM ${PYTHON_IMAGE} AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/meshwave/bin:$PATH \
    MESHWAVE_DATA_DIR=/data \
    MESHWAVE_PORT=8000 \
    NUMBA_CACHE_DIR=/opt/meshwave/numba-cache
COPY --from=build /opt/meshwave /opt/meshwave
COPY docker/entrypoint.sh /usr/local/bin/meshwave-entrypoint
RUN groupadd --system --gid 10001 meshwave \
 && useradd --system --uid 10001 --gid meshwave --home-dir /data --no-create-home meshwave \
 && mkdir -p /data "$NUMBA_CACHE_DIR" \
 && chown meshwave:meshwave /data "$NUMBA_CACHE_DIR" \
 && chmod 0755 /usr/local/bin/meshwave-entrypoint
USER meshwave:meshwave
# compile the codec's numba kernels once, into the image; the entrypoint makes them usable
# under a read-only root too (numba only loads a cache from a directory it can write)
RUN python -c "from codec.jit import warm_up; warm_up()"
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; url = 'http://127.0.0.1:%s/healthz' % os.environ.get('MESHWAVE_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(url, timeout=4).status == 200 else 1)"]
ENTRYPOINT ["meshwave-entrypoint"]
CMD ["serve", "--host", "0.0.0.0", "--data-dir", "/data"]
