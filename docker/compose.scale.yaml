# marloc scaled out: PostGIS (references), Redis (jobs, continuity, rate limits, the arq job queue), HAProxy
# (docker/haproxy.cfg, the same file the tests start) and N stateless replicas.
#   docker compose -f docker/compose.scale.yaml up --build
# Docker cannot run on the project's machines: this file is NOT run by CI. What it wires together is tested
# there piece by piece without containers (tests/test_scale.py: HAProxy + 2 replicas + Redis on loopback).
# Keys go in docker/.env (MARLOC_ADMIN_API_KEYS=..., MARLOC_CLIENT_API_KEYS=...). To run more replicas, copy a
# replica block (marloc3, ...) and add MARLOC_REPLICA_3=marloc3:8080 to the balancer (up to 8 in haproxy.cfg).
# References (records, images, features) live in PostGIS (MARLOC_STORE_URL; blobs in PostgreSQL by default),
# so replicas need no shared volume and may run on any host.

x-replica: &replica
  build:
    context: ..
    dockerfile: docker/Dockerfile
  environment: &replica-env
    MARLOC_ADMIN_API_KEYS: ${MARLOC_ADMIN_API_KEYS:?set MARLOC_ADMIN_API_KEYS}
    MARLOC_CLIENT_API_KEYS: ${MARLOC_CLIENT_API_KEYS:-}
    MARLOC_REDIS_URL: redis://redis:6379/0
    MARLOC_REDIS_PREFIX: "marloc:"
    MARLOC_STORE_URL: postgresql://marloc:${POSTGRES_PASSWORD:-marloc}@postgis:5432/marloc
  depends_on:
    redis:
      condition: service_healthy
    postgis:
      condition: service_healthy
  restart: unless-stopped

services:
  postgis:
    image: postgis/postgis:15-3.4
    environment:
      POSTGRES_USER: marloc
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-marloc}
      POSTGRES_DB: marloc
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U marloc -d marloc"]
      interval: 5s
      retries: 20

  redis:
    image: redis:7
    # State and queue only: a restart loses queued jobs and device continuity, never references.
    command: ["redis-server", "--save", "", "--appendonly", "no", "--maxmemory-policy", "noeviction"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 20

  marloc1:
    <<: *replica
  marloc2:
    <<: *replica

  balancer:
    image: haproxy:2.6
    ports:
      - "8080:8080"
    environment:
      MARLOC_LB_BIND: 0.0.0.0:8080
      MARLOC_LB_TIMEOUT_S: "130"
      MARLOC_REPLICA_1: marloc1:8080
      MARLOC_REPLICA_2: marloc2:8080
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    depends_on:
      - marloc1
      - marloc2
    restart: unless-stopped

volumes:
  pgdata:
