# docker compose -f docker/compose.yaml up --build
# Needs MESHWAVE_API_KEYS in the environment or in an .env file next to this file:
# the API binds 0.0.0.0 inside the container and refuses to start without keys.
# The root filesystem is read-only: the entrypoint copies the codec kernels compiled into the
# image to the /tmp tmpfs, since numba only loads a cache it can write.
name: meshwave

services:
  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: meshwave:latest
    restart: unless-stopped
    environment:
      MESHWAVE_API_KEYS: ${MESHWAVE_API_KEYS:?set MESHWAVE_API_KEYS (comma-separated, >= 8 chars each)}
      MESHWAVE_DATA_DIR: /data
      MESHWAVE_WORKERS: ${MESHWAVE_WORKERS:-2}
      MESHWAVE_CORS_ORIGINS: ${MESHWAVE_CORS_ORIGINS:-}
    ports:
      - "${MESHWAVE_HOST_PORT:-8000}:8000"
    volumes:
      - meshwave-data:/data
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true

volumes:
  meshwave-data:
