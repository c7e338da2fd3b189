# syntax=docker/dockerfile:1
# LLGD's service image: the ONNX model bundle is built with torch in the first stage, and
# served without torch in the second. Build and run (docs/deploy.md):
#
#   docker build -t llgd:0.1.0 .
#   docker run --rm -p 8000:8000 llgd:0.1.0
#
# `make image-test` builds this file for real without a Docker engine (buildah, from a
# stand-in base) and runs the image's CMD; tests/deploy/ checks it statically (hadolint, a
# parse of its stages), runs the build stage's export in a tree holding exactly what that
# stage copies, and serves the default bundle from a venv with exactly the runtime's packages.

# Where the packages come from. The defaults are the public ones, and the image built with
# them is the one users get; behind a mirror or a proxy, pass your own with --build-arg:
#   BASE_IMAGE           both stages' base (a python:3.11-slim from your registry)
#   PIP_INDEX_URL        pip's index (default PyPI)
#   PIP_EXTRA_INDEX_URL  more indexes, space-separated (default none)
#   PIP_FIND_LINKS       folders or pages of wheels (default none)
#   PIP_CERT             a CA bundle for a TLS-inspecting proxy (default: the base's own)
#   TORCH_INDEX_URL      where the CPU torch wheel comes from (default PyTorch's CPU index)
# pip reads the PIP_* ones from the environment, which is where a RUN sees an ARG; they
# exist only while the build runs (no ENV), and a file they name has to be in the build
# (docker build --build-context / a bind mount): nothing of it is written into the image.
ARG BASE_IMAGE=python:3.11-slim

# ---- stage 1: export models/default/model.pt to an ONNX bundle (torch, CPU build) ----
FROM ${BASE_IMAGE} AS bundle

ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_EXTRA_INDEX_URL
ARG PIP_FIND_LINKS
ARG PIP_CERT
# The same pin as the Makefile's TORCH_PIN. From PyPI's default index torch would come
# with the CUDA libraries (several GB); PyTorch's CPU index has the CPU-only wheel.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
RUN pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"

# The core dependencies and the train extra, read from pyproject.toml (the one place they
# are declared) before the sources are copied, so that a code change keeps this layer.
# torch is already installed, so the train extra's torch range adds nothing.
COPY pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; print('\n'.join(p['dependencies'] + p['optional-dependencies']['train']))" > /tmp/train-requirements.txt \
    && pip install --no-cache-dir -r /tmp/train-requirements.txt

COPY core/ core/
COPY model/ model/
COPY export/ export/
# The export checks the bundle it writes through the service's own loader
# (export/parity.py loads it with service.runtime.Bundle), so that what passes here is what
# the runtime serves: service/ is needed here too, though only the runtime stage runs it.
# tests/deploy/test_build_stage.py runs the export in a tree of exactly these COPYs.
COPY service/ service/
COPY models/default/ models/default/
# The export checks ONNX Runtime against torch on held-out samples and fails the build if
# they disagree. As `make bundle`, the bundle holds float32 and int8 encoders; the service
# picks one on the machine that runs the image (LLGD_PRECISION=auto: int8 with VNNI or AMX,
# float32 elsewhere; docs/export.md), so the build machine's CPU does not decide. The
# export's measurements go to /out/bundle.report.json, which the runtime stage leaves out.
RUN python -m export --checkpoint models/default/model.pt --evaluation models/default/evaluation.json --out /out/bundle --quantize int8

# ---- stage 2: the runtime, no torch, no compilers, no training code ----
FROM ${BASE_IMAGE} AS runtime

ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_EXTRA_INDEX_URL
ARG PIP_FIND_LINKS
ARG PIP_CERT

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
WORKDIR /app

# Exactly the locked serve dependencies: the lock is complete (pip-compile of the serve
# extra), so --no-deps installs nothing it does not name and pip check proves nothing is
# missing. It carries no hashes yet; with `pip-compile --generate-hashes` add --require-hashes.
COPY requirements/serve.lock requirements/serve.lock
RUN pip install --no-cache-dir --no-deps -r requirements/serve.lock && pip check

RUN useradd --system --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin llgd

# Code and bundle stay owned by root: the service only reads them.
COPY core/ core/
COPY service/ service/
COPY --from=bundle /out/bundle/ bundles/default/
RUN python -m compileall -q core service

# Settings (service/settings.py; every LLGD_* variable is in docs/service.md). Listen on
# all interfaces inside the container. Threads are explicit: a CPU quota (docker --cpus, a
# Kubernetes limit) does not narrow the affinity mask that LLGD_THREADS=0 reads, so "auto"
# would count the host's cores. 2 requests x 1 thread = 2 cores; change both together.
ENV LLGD_BUNDLE_DIR=/app/bundles/default \
    LLGD_HOST=0.0.0.0 \
    LLGD_PORT=8000 \
    LLGD_THREADS=1 \
    LLGD_MAX_CONCURRENCY=2 \
    LLGD_MAX_QUEUE=16 \
    LLGD_DRAIN_SECONDS=1 \
    LLGD_GRACE_SECONDS=20 \
    LLGD_LOG_LEVEL=INFO \
    ORT_DISABLE_TELEMETRY=1
# ORT_DISABLE_TELEMETRY: ONNX Runtime otherwise keeps a telemetry device ID under
# $HOME/.cache/Microsoft/DeveloperTools; the image's root file system is read-only in
# compose.yaml and deploy/k8s, and a robot's service has no business phoning home.

USER 10001:10001
EXPOSE 8000
# /healthz answers as soon as the process listens (readiness is /readyz); slim has no curl.
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('LLGD_PORT', '8000') + '/healthz', timeout=4)"]
# SIGTERM is what `docker stop` and Kubernetes send: /readyz turns 503, requests drain for
# LLGD_DRAIN_SECONDS, in-flight ones finish within LLGD_GRACE_SECONDS (service/__main__.py).
STOPSIGNAL SIGTERM
# Exec form: python is PID 1 and receives the signal itself (no shell in between).
CMD ["python", "-m", "service"]
