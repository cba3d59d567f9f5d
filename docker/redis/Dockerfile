# Redis for the session store, from Debian's redis-server on the same base as the service image
# (no image registry is reachable here). Sessions are a cache of what the SDK can re-encode, so no
# persistence; maxmemory + volatile-lru: under memory pressure the least recently used session goes
# (a 404 the SDK answers by re-encoding), never a write error.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}
RUN apt-get update \
 && apt-get install -y --no-install-recommends redis-server \
 && rm -rf /var/lib/apt/lists/*
USER redis
EXPOSE 6379
HEALTHCHECK --interval=5s --timeout=2s --retries=3 CMD ["redis-cli", "ping"]
ENTRYPOINT ["redis-server", "--bind", "0.0.0.0", "--protected-mode", "no", "--save", "", "--appendonly", "no", \
            "--maxmemory-policy", "volatile-lru"]
CMD ["--maxmemory", "512mb"]
