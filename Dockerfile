# riskscreen scoring service image: HTTP :8000 and gRPC :50051, serving the bundled model.
#
#   CPU (default):  docker build -t riskscreen .
#   CUDA:           docker build -t riskscreen:cuda \
#                     --build-arg BASE_IMAGE=nvidia/cuda:12.4.1-cudnn-runtime-ubuntu22.04 \
#                     --build-arg ONNXRUNTIME_PACKAGE=onnxruntime-gpu==1.32.0 .
#   run:            docker run -p 8000:8000 -p 50051:50051 riskscreen [serve options]
#
# Only the service's runtime dependencies are installed (service/requirements.txt: no torch,
# matplotlib, pandas or grpcio-tools), at the versions pinned in constraints.txt.
# tests/test_service_docker.py runs this file's `python -m ...` RUN lines in a fresh virtual
# environment and serves from it, so keep each install a single `RUN python -m pip install` line.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG ONNXRUNTIME_PACKAGE=onnxruntime==1.32.0
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH \
    PYTHONPATH=/app \
    RISKSCREEN_HOST=0.0.0.0 \
    NUMBA_CACHE_DIR=/opt/numba-cache
# NUMBA_CACHE_DIR: the non-root user cannot write next to the code. The compiled loops are
# built into it below (python -m service.precompile), so a container loads them (about 2 s)
# instead of compiling them at every start (about 30 s); on a CPU unlike the build machine's,
# numba compiles them again there, once per container, during warm-up, not per request

# CUDA base images have no Python 3.11: install it there (python:3.11-slim already has it)
RUN command -v python3.11 >/dev/null 2>&1 || (apt-get update \
    && apt-get install -y --no-install-recommends python3.11 python3.11-venv \
    && rm -rf /var/lib/apt/lists/*)
RUN python3.11 -m venv /opt/venv

WORKDIR /app
# every install is constrained to the exact versions the test suite runs against (constraints.txt)
COPY constraints.txt constraints.txt
COPY service/requirements.txt service/requirements.txt
RUN python -m pip install -c constraints.txt -r service/requirements.txt ${ONNXRUNTIME_PACKAGE}
# the database sink (serve --sink URL; imported only when it is set): store/requirements.txt
COPY store/requirements.txt store/requirements.txt
RUN python -m pip install -c constraints.txt -r store/requirements.txt

COPY proto/ proto/
COPY risk_labels/ risk_labels/
COPY model/ model/
COPY service/ service/
COPY store/ store/
# gRPC stubs are generated here, at build time; grpcio-tools is needed for this step only
RUN python -m pip install -c constraints.txt grpcio-tools
RUN python -m service.grpc_stubs
RUN python -m pip uninstall -y grpcio-tools

RUN useradd --system --uid 10001 --no-create-home riskscreen
RUN mkdir -p /opt/numba-cache && chown riskscreen /opt/numba-cache
USER riskscreen
# as the service user, so that it can add to the cache where its CPU differs from the build's
RUN python -m service.precompile

EXPOSE 8000 50051
HEALTHCHECK --interval=15s --timeout=3s --start-period=120s --retries=3 \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v2/health/live', timeout=2)"

ENTRYPOINT ["python", "-m", "service", "serve"]
