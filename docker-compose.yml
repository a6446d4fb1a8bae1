# helixlab scaled out: PostgreSQL, Redis, a one-shot schema migration, the API and two
# workers, sharing one blob volume.
#
#   docker compose up --build -d
#   docker compose exec api helixlab token create --scope write
#   curl http://127.0.0.1:8000/api/v1/health
#
# Docker cannot run on the machines helixlab is developed on: this file has not been run
# there. It sets the same settings (services/settings.py) as the PostgreSQL + Redis tests,
# DATABASE_URL, REDIS_URL and HELIXLAB_BLOB_DIR, and tests/test_compose.py checks that.
#
# The schema is migrated once, by `migrate`, before the API and the workers start. They also
# run `upgrade head` when they start, but three containers doing that at once on an empty
# database would race to create the same tables and all but one would fail; once `migrate`
# has finished, their upgrade finds the head revision and does nothing.

x-helixlab: &helixlab
  build: .
  image: helixlab:local
  environment:
    DATABASE_URL: postgresql+psycopg://helixlab:${POSTGRES_PASSWORD:-helixlab}@postgres:5432/helixlab
    REDIS_URL: redis://redis:6379/0
    # every API and worker container reads and writes the same blobs
    HELIXLAB_BLOB_DIR: /blobs
  volumes:
    - blobs:/blobs
  restart: unless-stopped
  depends_on:
    postgres:
      condition: service_healthy
    redis:
      condition: service_healthy
    migrate:
      condition: service_completed_successfully

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: helixlab
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-helixlab}
      POSTGRES_DB: helixlab
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "--username", "helixlab", "--dbname", "helixlab"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  # the queue carries only job ids (the job rows are the truth, and a job the queue lost is
  # queued again), so Redis keeps no volume
  redis:
    image: redis:7
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  migrate:
    <<: *helixlab
    command: ["helixlab", "migrate"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      disable: true

  api:
    <<: *helixlab
    command: ["helixlab", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-worker"]
    ports:
      - "8000:8000"
    healthcheck:
      # the image's own check: slim has no curl, and a degraded service answers 503
      test:
        - CMD
        - python
        - -c
        - import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=4)
      interval: 15s
      timeout: 5s
      start_period: 30s
      retries: 3

  worker:
    <<: *helixlab
    command: ["helixlab", "worker"]
    deploy:
      replicas: 2
    # a worker serves no HTTP: the image's check of /api/v1/health does not apply
    healthcheck:
      disable: true

volumes:
  blobs:
  postgres:
