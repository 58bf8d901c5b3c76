# marloc service image: slim, non-root, models baked in (they ship in the repository under models/).
# Docker cannot run on the project's machines: this file is not built by CI; what it decides (command, environment)
# is read and resolved by tests/test_deploy_compose.py. The base image is named by tag (see docs/deploy.md,
# "Pinning base images", for resolving it to a digest where Docker runs).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    MARLOC_CACHE_DIR=/data/cache MARLOC_MODELS_DIR=/app/models
# onnxruntime and OpenCV need libgomp at run time.
RUN apt-get update && apt-get install -y --no-install-recommends libgomp1 && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 marloc && mkdir -p /data/cache && chown -R marloc /data

WORKDIR /app
# Dependencies first, from the hash-locked file (tests/test_lockfile.py: it agrees with pyproject's pins), so a
# source change does not re-install them; then the two packages without resolving anything again.
COPY requirements.lock ./
RUN pip install --require-hashes -r requirements.lock
COPY pyproject.toml README.md openapi.yaml ./
COPY service ./service
COPY reference_cache ./reference_cache
COPY models ./models
COPY clients ./clients
RUN pip install --no-deps . ./clients/python

USER marloc
VOLUME ["/data/cache"]
EXPOSE 8080
# Keys come from MARLOC_ADMIN_API_KEYS / MARLOC_CLIENT_API_KEYS: without keys marloc refuses to bind 0.0.0.0.
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s \
    CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8080/readyz').status != 200)"
# No store flag here: a flag would win over MARLOC_STORE_URL (compose.scale.yaml's shared PostGIS store). The store
# is MARLOC_STORE_URL when set, else MARLOC_CACHE_DIR (/data/cache, the volume above): tests/test_deploy_compose.py
# resolves each compose service's effective settings from these files.
CMD ["marloc", "serve", "--host", "0.0.0.0", "--port", "8080"]
