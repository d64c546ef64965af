# docker compose -f docker/compose.yaml --profile local up --build   PostgreSQL, the API and a worker
#                                                                    service (2 worker processes)
# docker compose -f docker/compose.yaml --profile ray up --build     PostgreSQL, the API, a Ray head, 2 Ray
#                                                                    nodes and the Ray executor's claimer
#
# Every setting comes from the environment (RLTRAIN_*, README "Commands and settings"); the one database
# URL below is the shared record for the API, each worker and the Ray executor. Scale the workers with
# `--scale worker=N`, the Ray nodes with `--scale ray-node=N`.
x-rltrain: &rltrain
  build: {context: .., dockerfile: docker/Dockerfile, args: {EXTRAS: "ray"}}
  image: rltrain:local
  environment: &env
    RLTRAIN_DATABASE_URL: postgresql+psycopg://rltrain:rltrain@postgres:5432/rltrain
    RLTRAIN_TORCH_THREADS: "1"
  depends_on:
    postgres: {condition: service_healthy}

services:
  postgres:
    image: postgres:16
    environment: {POSTGRES_USER: rltrain, POSTGRES_PASSWORD: rltrain, POSTGRES_DB: rltrain}
    volumes: ["pgdata:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "rltrain"]
      interval: 2s
      retries: 30

  api:
    <<: *rltrain
    # no workers of its own: they are the worker service (or the Ray cluster)
    command: ["rltrain", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    environment:
      <<: *env
      # the operator key; the first start also creates a key for user 'default' and prints it in the log
      RLTRAIN_API_KEY: ${RLTRAIN_API_KEY:?set RLTRAIN_API_KEY to a secret of at least 32 characters}
      # processes answering on port 8000 (README "More than one core for requests"); each up to one core
      RLTRAIN_API_PROCESSES: ${RLTRAIN_API_PROCESSES:-1}
    ports: ["8000:8000"]

  worker:
    <<: *rltrain
    command: ["rltrain", "worker", "--concurrency", "2"]
    deploy: {replicas: 1}
    depends_on:
      api: {condition: service_healthy}
    stop_grace_period: 30s
    healthcheck: {disable: true}  # no API in this container
    profiles: ["local"]

  ray-head:
    <<: *rltrain
    # the head runs no jobs (0 CPUs); 6380: not Redis's 6379
    command: ["ray", "start", "--head", "--port", "6380", "--num-cpus", "0", "--include-dashboard", "false",
              "--disable-usage-stats", "--block"]
    healthcheck:
      test: ["CMD", "ray", "status", "--address", "127.0.0.1:6380"]
      interval: 5s
      retries: 24
    profiles: ["ray"]

  ray-node:
    <<: *rltrain
    command: ["ray", "start", "--address", "ray-head:6380", "--disable-usage-stats", "--block"]
    deploy: {replicas: 2}
    depends_on:
      ray-head: {condition: service_healthy}
    healthcheck: {disable: true}
    profiles: ["ray"]

  ray-claimer:
    <<: *rltrain
    command: ["rltrain", "worker", "--executor", "ray", "--ray-address", "ray-head:6380"]
    depends_on:
      api: {condition: service_healthy}
      ray-head: {condition: service_healthy}
    stop_grace_period: 40s
    healthcheck: {disable: true}
    profiles: ["ray"]

volumes:
  pgdata:
