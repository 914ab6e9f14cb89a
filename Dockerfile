# mintrl images. Two targets, both from BASE_IMAGE (any Debian/Ubuntu-like image with python3 >= 3.10
# and its venv module):
#
#   learner   the learner (torch; CPU torch from TORCH_INDEX_URL, PyPI's CUDA build for GPUs)
#   actor     actors and the evaluator: numpy, Meta-World, Zenoh; no torch (replicate these)
#
#   docker build --target actor   -t mintrl-actor .
#   docker build --target learner -t mintrl-learner .
#   docker build --target learner -t mintrl-learner:cuda --build-arg TORCH_INDEX_URL=https://pypi.org/simple .
#
# The learner image carries gcc/g++ (and Python's headers) for torch.compile; leave them out with
# --build-arg COMPILER_PACKAGES= (the update then runs eagerly).
#
# Needs BuildKit (the default builder since Docker 23; DOCKER_BUILDKIT=1 on 20.10). Behind a
# TLS-intercepting proxy, hand pip your CA bundle as a build secret; it is mounted only while pip
# runs and never stored in an image layer:
#   docker build --secret id=pip_cert,src=/etc/ssl/certs/ca-certificates.crt ...
# Nothing else is a secret: the images hold code and packages only, and run as user "mintrl".

ARG BASE_IMAGE=python:3.11-slim-bookworm

# -- base: what every stage shares ------------------------------------------------------------
FROM ${BASE_IMAGE} AS base
LABEL org.opencontainers.image.title=mintrl \
      org.opencontainers.image.description="mintrl: distributed multi-task SAC with Mint on Meta-World"
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    LANG=C.UTF-8
RUN useradd --uid 10001 --user-group --create-home --home-dir /home/mintrl --shell /bin/sh mintrl \
 && mkdir -p /app/runs && chown mintrl:mintrl /app/runs

# -- wheel: build the mintrl wheel and its torch-free requirement list (build tools stay here) --
FROM base AS wheel
ARG PIP_INDEX_URL=https://pypi.org/simple
COPY pyproject.toml README.md /src/
COPY shared /src/shared
COPY services /src/services
COPY deploy/docker/requirements.py /src/
RUN --mount=type=secret,id=pip_cert \
    --mount=type=cache,target=/root/.cache/pip \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
 && python3 -m venv /opt/build \
 && /opt/build/bin/pip wheel --index-url "$PIP_INDEX_URL" --no-deps --wheel-dir /dist /src \
 && python3 /src/requirements.py /dist/mintrl-*.whl /dist/requirements.txt

# -- actor: actors and the evaluator, no torch -------------------------------------------------
FROM base AS actor
ARG PIP_INDEX_URL=https://pypi.org/simple
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
COPY --from=wheel /dist/requirements.txt /tmp/requirements.txt
RUN --mount=type=secret,id=pip_cert \
    --mount=type=cache,target=/root/.cache/pip \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
 && pip install --index-url "$PIP_INDEX_URL" -r /tmp/requirements.txt
COPY --from=wheel /dist/ /tmp/dist/
RUN pip install --no-index --no-deps /tmp/dist/mintrl-*.whl \
 && rm -rf /tmp/dist /tmp/requirements.txt \
 && ! python -c "import torch" 2>/dev/null
WORKDIR /app
USER mintrl
CMD ["python", "-m", "services.actor", "--help"]

# -- learner: torch + the same packages --------------------------------------------------------
FROM base AS learner
ARG PIP_INDEX_URL=https://pypi.org/simple
# CPU-only torch by default (about 200 MB); https://pypi.org/simple gives the CUDA build (GPUs).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_SPEC="torch>=2.2"
# torch.compile's toolchain: inductor's CPU kernels need a C++ compiler and Python's headers,
# Triton's CUDA launchers a C compiler; without them `--compile auto` runs the update eagerly
# (1.15-1.2x slower at paper sizes on a CPU). COMPILER_PACKAGES= (empty) leaves them out.
ARG COMPILER_PACKAGES="gcc g++"
RUN if [ -n "$COMPILER_PACKAGES" ]; then \
      pkgs="$COMPILER_PACKAGES"; \
      python3 -c "import os, sys, sysconfig; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h')))" \
        || pkgs="$pkgs python3-dev"; \
      export DEBIAN_FRONTEND=noninteractive \
      && apt-get update -q && apt-get install -y -q --no-install-recommends $pkgs \
      && rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb; \
    fi
RUN python3 -m venv /opt/venv
# short OpenMP spin before sleeping: 1.24x end to end on a shared 2-core box (BENCHMARKS.md);
# compiled kernels cached in the runs volume, so a restarted learner compiles in seconds (code
# the learner loads: the volume is trusted as its checkpoints already are)
ENV PATH=/opt/venv/bin:$PATH \
    GOMP_SPINCOUNT=30000 \
    TORCHINDUCTOR_CACHE_DIR=/app/runs/.cache/torchinductor \
    TRITON_CACHE_DIR=/app/runs/.cache/triton
RUN --mount=type=secret,id=pip_cert \
    --mount=type=cache,target=/root/.cache/pip \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
 && pip install --index-url "$TORCH_INDEX_URL" "$TORCH_SPEC"
COPY --from=wheel /dist/requirements.txt /tmp/requirements.txt
RUN --mount=type=secret,id=pip_cert \
    --mount=type=cache,target=/root/.cache/pip \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
 && pip install --index-url "$PIP_INDEX_URL" -r /tmp/requirements.txt
COPY --from=wheel /dist/ /tmp/dist/
RUN pip install --no-index --no-deps /tmp/dist/mintrl-*.whl \
 && rm -rf /tmp/dist /tmp/requirements.txt
WORKDIR /app
USER mintrl
CMD ["python", "-m", "services.learner", "--help"]
