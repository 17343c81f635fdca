# Production shape on one host: PostgreSQL + Redis, the API, two workers. The artifacts live in
# PostgreSQL (IRC_STORE=postgres): the containers share no volume, as API and workers on different
# hosts would not (docs/operations/deployment.md); each keeps its cache of bundles under /data.
#   docker compose up --build      then: docker compose exec api irc keys create --lab mylab
x-irc: &irc
  build: .
  environment:
    IRC_DATABASE_URL: postgresql+psycopg://irc:irc@postgres:5432/irc
    IRC_BROKER_URL: redis://redis:6379/0
    IRC_STORE: postgres
    IRC_TORCH_THREADS: "1"
  depends_on:
    postgres: {condition: service_healthy}
    redis: {condition: service_healthy}
    migrate: {condition: service_completed_successfully}

services:
  postgres:
    image: postgres:16
    environment: {POSTGRES_USER: irc, POSTGRES_PASSWORD: irc, POSTGRES_DB: irc}
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck: {test: ["CMD-SHELL", "pg_isready -U irc"], interval: 2s, retries: 30}
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck: {test: ["CMD", "redis-cli", "ping"], interval: 2s, retries: 30}
  migrate:
    build: .
    command: ["irc", "migrate"]
    environment:
      IRC_DATABASE_URL: postgresql+psycopg://irc:irc@postgres:5432/irc
      IRC_STORE: postgres
    depends_on:
      postgres: {condition: service_healthy}
  api:
    <<: *irc
    command: ["irc", "serve", "--no-worker", "--workers", "2", "--host", "0.0.0.0"]
    ports: ["8000:8000"]
    healthcheck: {test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"], interval: 5s, retries: 12}
  worker:
    <<: *irc
    command: ["irc", "worker", "--queues", "fit,train"]
    deploy: {replicas: 2}
    stop_grace_period: 60s

volumes:
  pgdata:
  redisdata:
