# docker compose -f docker/compose.yaml up --build
# The API (no workers of its own) and a worker service share one SQLite database on the data volume.
# For several hosts, set RLTRAIN_DATABASE_URL=postgresql+psycopg://... on both services instead.
services:
  api:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["rltrain", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    ports: ["8000:8000"]
    volumes: ["rltrain-data:/data"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 5s
      retries: 12
  worker:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["rltrain", "worker", "--concurrency", "2"]
    environment:
      RLTRAIN_TORCH_THREADS: "1"
    volumes: ["rltrain-data:/data"]
    depends_on:
      api: {condition: service_healthy}
    stop_grace_period: 30s

volumes:
  rltrain-data:
