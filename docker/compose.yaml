# marloc service + a persistent reference-cache volume. `docker compose -f docker/compose.yaml up --build`
# (from the repository root). Put the keys in docker/.env (MARLOC_ADMIN_API_KEYS=..., MARLOC_CLIENT_API_KEYS=...).
# Plain HTTP, so published on this host's loopback only: to serve a network, put TLS in front (the balancer of
# compose.scale.yaml does; docs/deploy.md, "TLS and the balancer"). The store is MARLOC_CACHE_DIR=/data/cache (the
# image's), the volume below (tests/test_deploy_compose.py resolves it from this file and the Dockerfile).
services:
  marloc:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "127.0.0.1:8080:8080"
    environment:
      MARLOC_ADMIN_API_KEYS: ${MARLOC_ADMIN_API_KEYS:?set MARLOC_ADMIN_API_KEYS}
      MARLOC_CLIENT_API_KEYS: ${MARLOC_CLIENT_API_KEYS:-}
    volumes:
      - marloc-cache:/data/cache
    restart: unless-stopped

volumes:
  marloc-cache:
