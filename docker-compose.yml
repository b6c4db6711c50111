# Production-style stack on one host: API, one worker per queue, Redis broker, PostgreSQL.
# The object store is a shared volume here; point MICROGEO_STORE_URL at s3://bucket/prefix
# (and MICROGEO_S3_ENDPOINT_URL at MinIO or similar) to spread workers over machines.
# Passwords have no defaults: put POSTGRES_PASSWORD and REDIS_PASSWORD in a `.env` file beside
# this one (mode 0600, never committed), e.g. `openssl rand -hex 24` for each; compose refuses
# to start without them. Only the API's port is published, on loopback: put a TLS proxy before it.
x-microgeo: &microgeo
  build: {context: ., dockerfile: deploy/Dockerfile}
  image: microgeo:latest
  environment:
    MICROGEO_ENV: production
    MICROGEO_HOME: /data
    MICROGEO_DATABASE_URL: postgresql://microgeo:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/microgeo
    MICROGEO_BROKER_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}@redis:6379/0
    MICROGEO_STORE_URL: file:///data/store
  volumes: [microgeo-data:/data]
  depends_on:
    redis: {condition: service_healthy}
    postgres: {condition: service_healthy}
  restart: unless-stopped

services:
  api:
    <<: *microgeo
    command: ["microgeo", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "2"]
    ports: ["127.0.0.1:8000:8000"]
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/v1/health"]
      interval: 10s
      timeout: 3s
      retries: 5
  worker-measure:
    <<: *microgeo
    command: ["microgeo", "worker", "--queues", "measure", "--concurrency", "2"]
  worker-synthesis:
    <<: *microgeo
    command: ["microgeo", "worker", "--queues", "synthesis", "--concurrency", "1"]
  worker-render:
    <<: *microgeo
    command: ["microgeo", "worker", "--queues", "render", "--concurrency", "1"]
  redis:
    image: redis:7-alpine
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}
    command: ["redis-server", "--appendonly", "yes", "--requirepass", "${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}"]
    volumes: [redis-data:/data]
    healthcheck:
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$REDIS_PASSWORD\" redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10
  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: microgeo
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
      POSTGRES_DB: microgeo
    volumes: [postgres-data:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U microgeo"]
      interval: 5s
      timeout: 3s
      retries: 10

volumes:
  microgeo-data:
  redis-data:
  postgres-data:
