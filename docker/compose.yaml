# Two replicas of the service sharing one Redis, behind a round-robin HAProxy (docker/README.md):
#
#   BASE_IMAGE=equigq/debian:bookworm docker-compose -f docker/compose.yaml up -d --build
#
# (from the repository root; the CPU torch wheel goes in docker/wheels/ first). Ports on the host:
# HOST_PORT (8000) the proxy; REPLICA_A_PORT / REPLICA_B_PORT (8001 / 8002) each replica directly,
# for checks; in production publish only the proxy.
x-replica: &replica
  image: equigq:0.1.0
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      BASE_IMAGE: ${BASE_IMAGE:-debian:bookworm-slim}
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
      EXTRAS: store               # the redis package: EQUIGQ_SESSION_STORE=redis://...
  environment:
    # Every EQUIGQ_* setting (service/README.md) can be given here; unset ones keep the defaults.
    # Not set to "" here: an empty EQUIGQ_TORCH_THREADS fails validation (it must be an int).
    EQUIGQ_SESSION_STORE: redis://redis:6379/0
    EQUIGQ_TORCH_THREADS: ${EQUIGQ_TORCH_THREADS:-1}   # one inference thread per replica and core
    EQUIGQ_LOG_LEVEL: ${EQUIGQ_LOG_LEVEL:-info}
    # EQUIGQ_API_KEYS: key-one-long-enough,key-two-long-enough
  # Trained checkpoints: mount a folder and point EQUIGQ_WEIGHTS at a file in it, e.g.
  # volumes: ["../runs:/weights:ro"]   and   EQUIGQ_WEIGHTS: /weights/equigqnet.pt
  depends_on: [redis]
  restart: unless-stopped
  stop_grace_period: 35s  # > EQUIGQ_SHUTDOWN_GRACE_S (30 s): in-flight requests finish on SIGTERM

services:
  redis:
    image: equigq-redis:0.1.0
    build:
      context: redis
      args:
        BASE_IMAGE: ${BASE_IMAGE:-debian:bookworm-slim}
    command: ["--maxmemory", "${REDIS_MAXMEMORY:-512mb}"]
    restart: unless-stopped

  equigq-a:
    <<: *replica
    ports:
      - "${REPLICA_A_PORT:-8001}:8000"

  equigq-b:
    <<: *replica
    ports:
      - "${REPLICA_B_PORT:-8002}:8000"

  proxy:
    image: equigq-proxy:0.1.0
    build:
      context: proxy
      args:
        BASE_IMAGE: ${BASE_IMAGE:-debian:bookworm-slim}
    ports:
      - "${HOST_PORT:-8000}:8080"
    depends_on: [equigq-a, equigq-b]
    restart: unless-stopped
