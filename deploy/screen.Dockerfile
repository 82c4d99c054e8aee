# The screening job of compose.yaml: the whole riskscreen CLI without torch (screen, label, top run
# on onnxruntime), with the database extra. Build from the repository root:
#   docker build -f deploy/screen.Dockerfile -t riskscreen-screen .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY proto/ proto/
COPY risk_labels/ risk_labels/
COPY model/ model/
COPY training/ training/
COPY service/ service/
COPY store/ store/
COPY riskscreen/ riskscreen/
RUN python -m pip install ".[db]" && python -m service.grpc_stubs

RUN useradd --system --uid 10001 --create-home riskscreen && mkdir /out && chown riskscreen /out
USER riskscreen

ENTRYPOINT ["riskscreen"]
