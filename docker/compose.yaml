# docker compose -f docker/compose.yaml up --build
# Needs MESHWAVE_API_KEYS in the environment or in an .env file next to this file:
# the API binds 0.0.0.0 inside the container and refuses to start without keys.
# The root filesystem is read-only: the entrypoint copies the codec kernels compiled into the
# image to the /tmp tmpfs, since numba only loads a cache it can write.
#
# Scale-out profile (service/README.md, "Scale-out"): two API replicas behind a load balancer,
# MESHWAVE_SCALE_WORKERS encoder workers, Redis (the job queue), PostgreSQL (metadata) and
# MinIO (blobs), instead of the single `api` above:
#   docker compose -f docker/compose.yaml --profile scale up --build --scale api=0
# It needs MESHWAVE_API_KEYS, MESHWAVE_TOKEN_SECRET (one read-token key for both replicas),
# MESHWAVE_PG_PASSWORD and MESHWAVE_S3_SECRET (>= 8 chars) in the environment or .env.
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

  # ---- scale-out profile -------------------------------------------------------------------
  postgres:
    profiles: [scale]
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: meshwave
      POSTGRES_DB: meshwave
      POSTGRES_PASSWORD: ${MESHWAVE_PG_PASSWORD:?set MESHWAVE_PG_PASSWORD}
    volumes:
      - meshwave-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "meshwave", "-d", "meshwave"]
      interval: 2s
      timeout: 3s
      retries: 30

  redis:
    profiles: [scale]
    image: redis:7
    restart: unless-stopped
    command: ["redis-server", "--appendonly", "yes"]  # queued jobs survive a Redis restart
    volumes:
      - meshwave-redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 2s
      timeout: 3s
      retries: 30

  minio:
    profiles: [scale]
    image: minio/minio:latest
    restart: unless-stopped
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: meshwave
      MINIO_ROOT_PASSWORD: ${MESHWAVE_S3_SECRET:?set MESHWAVE_S3_SECRET (>= 8 chars)}
    volumes:
      - meshwave-minio:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      timeout: 3s
      retries: 30

  bucket:  # makes the bucket once (with the image's boto3, as the service reaches MinIO)
    profiles: [scale]
    image: meshwave-scale:latest
    build: &scale-build
      context: ..
      dockerfile: docker/Dockerfile
      args:
        MESHWAVE_EXTRAS: s3,postgres,queue
    environment: &s3-env
      AWS_ENDPOINT_URL: http://minio:9000
      AWS_ACCESS_KEY_ID: meshwave
      AWS_SECRET_ACCESS_KEY: ${MESHWAVE_S3_SECRET:?set MESHWAVE_S3_SECRET (>= 8 chars)}
      AWS_DEFAULT_REGION: us-east-1
    entrypoint: ["python", "-c"]
    command:
      - |
        import boto3
        s3 = boto3.client("s3")
        if "meshwave" not in [b["Name"] for b in s3.list_buckets()["Buckets"]]:
            s3.create_bucket(Bucket="meshwave")
    depends_on:
      minio:
        condition: service_healthy
    restart: "no"

  api-a: &scale-api
    profiles: [scale]
    image: meshwave-scale:latest
    build: *scale-build
    restart: unless-stopped
    command: ["serve", "--host", "0.0.0.0", "--data-dir", "/data"]
    environment: &scale-env
      <<: *s3-env
      MESHWAVE_API_KEYS: ${MESHWAVE_API_KEYS:?set MESHWAVE_API_KEYS (comma-separated, >= 8 chars each)}
      MESHWAVE_TOKEN_SECRET: ${MESHWAVE_TOKEN_SECRET:?set MESHWAVE_TOKEN_SECRET (shared by the replicas)}
      MESHWAVE_DATABASE_URL: postgresql://meshwave:${MESHWAVE_PG_PASSWORD}@postgres:5432/meshwave
      MESHWAVE_BLOB_URL: s3://meshwave/data
      MESHWAVE_QUEUE_URL: redis://redis:6379/0
      MESHWAVE_DATA_DIR: /data  # scratch space only: the state is in PostgreSQL and MinIO
      MESHWAVE_CORS_ORIGINS: ${MESHWAVE_CORS_ORIGINS:-}
    volumes:
      - /data  # a volume of its own per container (uploads being received)
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
      bucket:
        condition: service_completed_successfully

  api-b: *scale-api

  worker:
    <<: *scale-api
    command: ["worker", "--data-dir", "/data"]
    environment:
      <<: *scale-env
      MESHWAVE_WORKERS: ${MESHWAVE_WORKER_PROCESSES:-1}  # encoder processes per container
    deploy:
      replicas: ${MESHWAVE_SCALE_WORKERS:-2}
    healthcheck:
      disable: true  # no HTTP port: `meshwave worker` is not a server

  lb:  # round-robin over the two replicas; uploads and streams pass through unbuffered
    profiles: [scale]
    image: nginx:1.27
    restart: unless-stopped
    volumes:
      - ./scale-nginx.conf:/etc/nginx/conf.d/default.conf:ro
    ports:
      - "${MESHWAVE_HOST_PORT:-8000}:8000"
    depends_on:
      - api-a
      - api-b

volumes:
  meshwave-data:
  meshwave-pg:
  meshwave-redis:
  meshwave-minio:
