# orch on CPUs: the image every node of docker/compose.yaml runs (Ray head, Ray workers, the CLI).
# Build from the repository root:  docker build -f docker/Dockerfile -t orch:cpu .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    MUJOCO_GL=egl OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
RUN apt-get update \
 && apt-get install -y --no-install-recommends git libegl1 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/orch
# torch first and alone: ARG TORCH_INDEX lets a build point pip at a CPU-only wheel index
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=""
RUN pip install ${TORCH_INDEX:+--index-url "$TORCH_INDEX"} "torch==${TORCH_VERSION}"

COPY pyproject.toml README.md ./
COPY orchestrator ./orchestrator
COPY workers ./workers
COPY db ./db
COPY configs ./configs
RUN pip install . && orch --help >/dev/null

# every setting comes from the environment (compose.yaml): ORCH_DB_URL, ORCH_STORE_URL,
# ORCH_S3_ENDPOINT_URL, AWS_*, RAY_ADDRESS
WORKDIR /work
CMD ["orch", "--help"]
