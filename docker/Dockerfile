# One image for the API and the workers. Build from the repository root:
#   docker build -f docker/Dockerfile -t rltrain .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    RLTRAIN_DATA_DIR=/data PIP_NO_CACHE_DIR=1

WORKDIR /app
# The CPU build of torch: the service needs no GPU, and the CUDA wheels are several GB.
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch>=2.3,<3"
COPY pyproject.toml README.md alembic.ini ./
COPY clients ./clients
COPY service ./service
COPY migrations ./migrations
RUN pip install -e ./clients -e . && useradd --create-home rltrain && mkdir -p /data && chown rltrain /data
USER rltrain
VOLUME ["/data"]
EXPOSE 8000
CMD ["rltrain", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "2"]
