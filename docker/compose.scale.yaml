# marloc scaled out: PostGIS (references), Redis (jobs, continuity, rate limits, the arq job queue), HAProxy
# (docker/haproxy.cfg, the same file the tests start: TLS, HTTP -> HTTPS redirect, HSTS, per-source limits) and
# N stateless replicas.
#   docker compose -f docker/compose.scale.yaml up --build
# Docker cannot run on the project's machines: this file is NOT run by CI. What it decides is resolved there from
# the files (tests/test_deploy_compose.py: each service's effective command, environment and so settings), and
# what it wires together is tested piece by piece without containers (tests/test_scale.py: HAProxy + 2 replicas
# + Redis on loopback; tests/test_balancer.py: the balancer's TLS and limits).
# Secrets go in docker/.env (never committed; compose refuses to start while one is missing):
#   MARLOC_ADMIN_API_KEYS=...  MARLOC_CLIENT_API_KEYS=...
#   POSTGRES_PASSWORD=$(openssl rand -hex 24)  REDIS_PASSWORD=$(openssl rand -hex 24)   (hex: URL-safe)
# and the TLS certificate in docker/tls/marloc.pem (chain + private key, readable by the haproxy user), or
# MARLOC_TLS_DIR=/path/to/dir holding marloc.pem. docs/deploy.md, "TLS and the balancer".
# To run more replicas, copy a replica block (marloc3, ...) and add MARLOC_REPLICA_3=marloc3:8080 to the balancer
# (up to 8 in haproxy.cfg). References (records, images, features) live in PostGIS (MARLOC_STORE_URL; blobs in
# PostgreSQL by default), so replicas need no shared volume and may run on any host.
# Images are named by tag: docs/deploy.md, "Pinning base images", resolves them to digests where Docker runs.

x-replica: &replica
  build:
    context: ..
    dockerfile: docker/Dockerfile
  environment: &replica-env
    MARLOC_ADMIN_API_KEYS: ${MARLOC_ADMIN_API_KEYS:?set MARLOC_ADMIN_API_KEYS}
    MARLOC_CLIENT_API_KEYS: ${MARLOC_CLIENT_API_KEYS:-}
    MARLOC_REDIS_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in docker/.env}@redis:6379/0
    MARLOC_REDIS_PREFIX: "marloc:"
    MARLOC_STORE_URL: postgresql://marloc:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}@postgis:5432/marloc
    # uvicorn takes the client's address from X-Forwarded-For only on connections from this address: the
    # balancer's, which replaces any client-sent value with the real one (per-source limits and logs see the
    # client, not the balancer; any other container's header is ignored).
    FORWARDED_ALLOW_IPS: ${MARLOC_BALANCER_IP:-172.30.0.10}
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
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}
      POSTGRES_DB: marloc
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U marloc -d marloc"]
      interval: 5s
      retries: 20

  redis:
    image: redis:7
    # The password reaches redis-server as configuration on its standard input (not on its command line, where
    # `ps` shows it); redis-cli (the health check) reads REDISCLI_AUTH itself.
    environment:
      REDISCLI_AUTH: ${REDIS_PASSWORD:?set REDIS_PASSWORD in docker/.env}
    # State and queue only: a restart loses queued jobs and device continuity, never references.
    command:
      - sh
      - -c
      - |
        exec redis-server - --save "" --appendonly no --maxmemory-policy noeviction <<EOF
        requirepass $$REDISCLI_AUTH
        EOF
    healthcheck:
      test: ["CMD-SHELL", "redis-cli ping | grep -q PONG"]
      interval: 5s
      retries: 20

  marloc1:
    <<: *replica
  marloc2:
    <<: *replica

  balancer:
    image: haproxy:2.6
    # HTTPS on 443 (TLS ends here); plain HTTP on 80 only answers 308 to https:// (HSTS on every HTTPS answer).
    ports:
      - "${MARLOC_HTTP_PORT:-80}:8080"
      - "${MARLOC_HTTPS_PORT:-443}:8443"
    environment:
      MARLOC_LB_BIND: 0.0.0.0:8080
      MARLOC_LB_TLS_BIND: 0.0.0.0:8443
      MARLOC_LB_CERT: /usr/local/etc/haproxy/tls/marloc.pem
      MARLOC_LB_HTTPS_PORT: ${MARLOC_HTTPS_PORT:-443}
      MARLOC_LB_TIMEOUT_S: "130"
      MARLOC_LB_MAX_CONN_PER_SOURCE: ${MARLOC_LB_MAX_CONN_PER_SOURCE:-64}
      MARLOC_LB_MAX_REQ_PER_10S: ${MARLOC_LB_MAX_REQ_PER_10S:-600}
      MARLOC_REPLICA_1: marloc1:8080
      MARLOC_REPLICA_2: marloc2:8080
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
      - ${MARLOC_TLS_DIR:-./tls}:/usr/local/etc/haproxy/tls:ro
    networks:
      default:
        ipv4_address: ${MARLOC_BALANCER_IP:-172.30.0.10}  # the replicas trust its X-Forwarded-For only
    depends_on:
      - marloc1
      - marloc2
    restart: unless-stopped

networks:
  default:  # every service's; fixed so that the balancer's address is known (MARLOC_SUBNET / MARLOC_BALANCER_IP)
    ipam:
      config:
        - subnet: ${MARLOC_SUBNET:-172.30.0.0/24}

volumes:
  pgdata:
