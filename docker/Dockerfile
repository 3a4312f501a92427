# One image for every role of an fe2dem deployment: router, API + macro server, micro workers.
# Build from the repository root:  docker build -f docker/Dockerfile -t fe2dem .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/opt/numba-cache \
    NUMBA_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    MPLBACKEND=Agg

WORKDIR /opt/fe2dem
COPY pyproject.toml README.md ./
COPY micro_worker ./micro_worker
COPY macro_server ./macro_server
COPY services ./services
COPY examples ./examples
RUN pip install --no-cache-dir . \
    # warm numba's on-disk cache once, so that N workers do not each compile at start-up
    && python -c "from services.cluster import warm_numba_cache; warm_numba_cache()" \
    && chmod -R a+rX "$NUMBA_CACHE_DIR" \
    && useradd --create-home --uid 1000 fe2dem \
    && mkdir -p /store && chown fe2dem /store

USER fe2dem
VOLUME ["/store"]
# the same `fe2dem` commands the tests run; compose.yaml picks the role
ENTRYPOINT ["fe2dem"]
CMD ["--help"]
