# docker compose -f docker/compose.yaml up --build     (from the repository root)
# The CPU torch wheel goes in docker/wheels/ first (docker/README.md); BASE_IMAGE may name a
# locally made base: BASE_IMAGE=equigq/debian:bookworm docker compose -f docker/compose.yaml up --build
services:
  equigq:
    image: equigq:0.1.0
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${BASE_IMAGE:-debian:bookworm-slim}
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
    ports:
      - "${HOST_PORT:-8000}:8000"
    environment:
      # Every EQUIGQ_* setting (service/README.md) can be given here; unset ones keep the defaults.
      # Not set to "" here: an empty EQUIGQ_TORCH_THREADS fails validation (it must be an int).
      EQUIGQ_LOG_LEVEL: ${EQUIGQ_LOG_LEVEL:-info}
      # EQUIGQ_API_KEYS: key-one-long-enough,key-two-long-enough
      # EQUIGQ_TORCH_THREADS: "4"
    # Trained checkpoints: mount a folder and point EQUIGQ_WEIGHTS at a file in it, e.g.
    # volumes: ["../runs:/weights:ro"]   and   EQUIGQ_WEIGHTS: /weights/equigqnet.pt
    restart: unless-stopped
    stop_grace_period: 35s  # > EQUIGQ_SHUTDOWN_GRACE_S (30 s): in-flight requests finish on SIGTERM
