# One image for every AirInteraction service (docker-compose.yml picks the command).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \
    AIRINT_CACHE=/cache AIRINT__RUNTIME__STATE_DIR=/state AIRINT__BASE__DATA_DIR=/state/base
WORKDIR /app

# CPU-only torch: the CUDA build is several GB larger and the services run on the CPU.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
COPY requirements.txt ./
RUN pip install --index-url "$TORCH_INDEX" torch==2.14.1 torchvision==0.29.1 \
 && pip install -r requirements.txt

COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY cli ./cli
COPY eval ./eval
COPY benchmarks ./benchmarks
COPY training ./training
COPY models ./models
RUN pip install --no-deps -e . \
 && airint fetch-weights

VOLUME ["/state", "/cache"]
EXPOSE 8000
CMD ["airint", "--help"]
