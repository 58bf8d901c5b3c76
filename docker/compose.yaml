# marloc service + a persistent reference-cache volume. `docker compose -f docker/compose.yaml up --build`
# (from the repository root). Put the keys in docker/.env (MARLOC_ADMIN_API_KEYS=..., MARLOC_CLIENT_API_KEYS=...).
services:
  marloc:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8080:8080"
    environment:
      MARLOC_ADMIN_API_KEYS: ${MARLOC_ADMIN_API_KEYS:?set MARLOC_ADMIN_API_KEYS}
      MARLOC_CLIENT_API_KEYS: ${MARLOC_CLIENT_API_KEYS:-}
    volumes:
      - marloc-cache:/data/cache
    restart: unless-stopped

volumes:
  marloc-cache:
