# One image for every role: Dask scheduler, Dask workers and the pointmill service.
# Build from the repository root:  docker build -f deploy/Dockerfile -t pointmill:latest .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    # one numeric thread per worker process: Dask workers run one chunk per thread
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1 \
    # the numba kernel cache, filled at build time (below) and read by every container
    NUMBA_CACHE_DIR=/var/cache/pointmill/numba

RUN apt-get update && apt-get install -y --no-install-recommends proj-data tini \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/pointmill
COPY pyproject.toml README.md ./
COPY pointmill ./pointmill
COPY catalog ./catalog
COPY workers ./workers
COPY service ./service
RUN pip install . && useradd --system --uid 1000 --home /var/lib/pointmill pointmill \
    && mkdir -p /var/lib/pointmill /data /out "$NUMBA_CACHE_DIR" \
    && chown pointmill /var/lib/pointmill /out "$NUMBA_CACHE_DIR"

USER pointmill
# Compile every numba kernel once now, so no container compiles at start and no two workers
# compile the same kernels at once. numba keys the cache by CPU: on a CPU other than the build
# machine's the kernels compile again on first use; --build-arg NUMBA_CPU_NAME=generic builds
# (and runs) kernels that fit any x86-64 CPU, at some speed cost.
ARG NUMBA_CPU_NAME=""
ENV NUMBA_CPU_NAME=${NUMBA_CPU_NAME}
RUN pointmill warmup && pointmill warmup --check
WORKDIR /var/lib/pointmill
EXPOSE 8000 8786 8787
ENTRYPOINT ["tini", "--"]
CMD ["pointmill", "--help"]
