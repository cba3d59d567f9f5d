# The grasp-scoring service (CPU). Build from the repository root:
#
#   cp /path/to/torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl docker/wheels/
#   docker build -f docker/Dockerfile -t equigq:0.1.0 .
#   docker run --rm -p 8000:8000 equigq:0.1.0
#
# Build arguments:
#   BASE_IMAGE       any Debian bookworm image: debian:bookworm-slim from a registry, or one made
#                    locally with docker/make-base-image.sh (debootstrap + docker import).
#   WHEELS           folder in the build context searched first by pip (--find-links). PyPI's
#                    torch is a CUDA build of several GB, so the CPU torch wheel must be found here
#                    or on TORCH_INDEX_URL; the build stops rather than pull the CUDA one.
#   TORCH_INDEX_URL  e.g. https://download.pytorch.org/whl/cpu, where it is reachable.
#   PIP_INDEX_URL    PyPI or a mirror of it, for everything else.
# Behind a TLS-intercepting proxy, copy its CA certificate to docker/certs/ (see docker/README.md).
# See docker/README.md.

ARG BASE_IMAGE=debian:bookworm-slim

# ---- build: a venv in /opt/venv with the service and its dependencies --------------------------
FROM ${BASE_IMAGE} AS build
ARG WHEELS=docker/wheels
ARG TORCH_INDEX_URL=
ARG PIP_INDEX_URL=https://pypi.org/simple
# optional extras of pyproject.toml to add, comma-separated: "store" (redis, for
# EQUIGQ_SESSION_STORE=redis://...; docker/compose.yaml sets it), "scale" (+ Ray Serve)
ARG EXTRAS=
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_INDEX_URL=${PIP_INDEX_URL}
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/*
# Behind a TLS-intercepting proxy pip needs the proxy's CA: docker/certs/*.crt (if any) are trusted
# here, in the build stage only; the runtime image makes no outbound TLS connections.
COPY docker/certs/ /usr/local/share/ca-certificates/
RUN update-ca-certificates >/dev/null
ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt
RUN python3 -m venv /opt/venv
COPY ${WHEELS}/ /wheels/
COPY docker/requirements.lock /src/docker/requirements.lock
# torch first, on its own layer: the biggest download, and the step that must not go to PyPI. The
# lock pins torch==2.13.0+cpu, a local version PyPI does not have: only the wheel in WHEELS or the
# CPU index can satisfy it, so a CUDA build is never pulled in by accident.
RUN set -eu; \
    if [ -n "${TORCH_INDEX_URL}" ]; then src="--extra-index-url ${TORCH_INDEX_URL}"; \
    elif ls /wheels/torch-*+cpu-*.whl >/dev/null 2>&1; then src=""; \
    else echo "no CPU torch wheel in ${WHEELS}/ and no TORCH_INDEX_URL: see docker/README.md" >&2; exit 1; fi; \
    /opt/venv/bin/pip install --find-links /wheels $src -c /src/docker/requirements.lock torch; \
    /opt/venv/bin/python -c "import torch, sys; sys.exit(torch.version.cuda is not None)"
# Dependencies before sources: editing the code then rebuilds only the last, small layer.
# Every dependency pyproject.toml names except pybullet (~280 MB, used only by sim/, which the
# service never imports), plus those of the EXTRAS, pinned by the lock file.
COPY pyproject.toml /src/
RUN set -eu; cd /src; \
    EXTRAS="${EXTRAS}" /opt/venv/bin/python -c "import os, tomllib; p = tomllib.load(open('pyproject.toml','rb'))['project']; ds = p['dependencies'] + [d for e in os.environ['EXTRAS'].split(',') if e for d in p['optional-dependencies'][e]]; print('\n'.join(d for d in ds if not d.startswith('pybullet')))" > /tmp/requirements.txt; \
    /opt/venv/bin/pip install --find-links /wheels -c docker/requirements.lock -r /tmp/requirements.txt; \
    rm -rf /opt/venv/lib/python3.11/site-packages/torch/include
COPY README.md /src/
COPY model /src/model
COPY planners /src/planners
COPY service /src/service
COPY clients /src/clients
COPY sim /src/sim
COPY bench /src/bench
COPY cli /src/cli
RUN set -eu; cd /src; \
    /opt/venv/bin/pip install --no-deps -c docker/requirements.lock . ; \
    find /opt/venv -name '__pycache__' -prune -exec rm -rf {} +

# ---- runtime: the venv plus the shared libraries open3d links ----------------------------------
FROM ${BASE_IMAGE}
ENV DEBIAN_FRONTEND=noninteractive
# open3d links libGL/libEGL/libX11/libusb/libudev at import time; torch and open3d need libgomp.
# Mesa's DRI drivers and the LLVM/Z3 they pull in (~160 MB) are loaded only when a GL context is
# made, which the service never does (it renders nothing), so they are deleted in the same layer.
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 libgomp1 libgl1 libegl1 libx11-6 libusb-1.0-0 libudev1 \
 && rm -rf /var/lib/apt/lists/* /usr/lib/x86_64-linux-gnu/dri /usr/lib/x86_64-linux-gnu/libLLVM-15.so* \
           /usr/lib/x86_64-linux-gnu/libz3.so*
COPY --from=build /opt/venv /opt/venv
RUN useradd --system --uid 10001 --home-dir /home/equigq --create-home equigq
USER equigq
WORKDIR /home/equigq
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 MPLCONFIGDIR=/tmp
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD ["python3", "-c", "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/ready', timeout=2).status != 200)"]
# Configuration: EQUIGQ_* environment variables (service/README.md), e.g. -e EQUIGQ_API_KEYS=...
ENTRYPOINT ["equigq", "serve", "--host", "0.0.0.0", "--port", "8000"]
