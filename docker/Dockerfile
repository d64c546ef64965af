# One image for the API, the workers, the Ray executor's claimer and the Ray nodes. Build from the
# repository root:
#   docker build -f docker/Dockerfile -t rltrain .                     (add --build-arg EXTRAS=ray for Ray)
# Every setting comes from the environment (RLTRAIN_*); it runs as the unprivileged user rltrain.
FROM python:3.11-slim

ARG EXTRAS=""
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    RLTRAIN_DATA_DIR=/data PIP_NO_CACHE_DIR=1

WORKDIR /app
# The CPU build of torch: the agents train on the CPU, and the CUDA wheels are several GB.
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch>=2.3,<3"
COPY pyproject.toml README.md alembic.ini ./
COPY clients ./clients
COPY service ./service
COPY migrations ./migrations
RUN pip install -e ./clients -e ".${EXTRAS:+[$EXTRAS]}" \
    && useradd --create-home --uid 10001 rltrain && mkdir -p /data && chown rltrain /data
USER rltrain
VOLUME ["/data"]
EXPOSE 8000
# The API's health (the database can be written); other roles override or ignore it.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD python -c "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)" || exit 1
CMD ["rltrain", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "2"]
