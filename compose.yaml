# riskscreen beside its scenario database.
#
#   docker compose up -d db riskscreen     # PostgreSQL (healthy first), then the service with --sink
#   docker compose run --rm screen         # the one-shot screening job (also run once by `up`)
#
# Recordings come from RISKSCREEN_DATA (default ../shared/data/interaction, mounted read-only);
# the database password from RISKSCREEN_DB_PASSWORD. tests/test_compose.py checks this file's
# structure and runs the same commands outside containers against a local PostgreSQL.
name: riskscreen

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: riskscreen
      POSTGRES_PASSWORD: ${RISKSCREEN_DB_PASSWORD:-riskscreen}
      POSTGRES_DB: riskscreen
    volumes:
      - pgdata:/var/lib/postgresql/data
    ports:
      - "127.0.0.1:5433:5432"  # psql from the host: psql -h 127.0.0.1 -p 5433 -U riskscreen riskscreen
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U riskscreen -d riskscreen"]
      interval: 5s
      timeout: 3s
      retries: 20
      start_period: 10s
    restart: unless-stopped

  riskscreen:
    build:
      context: .
      dockerfile: Dockerfile
    image: riskscreen:latest
    environment:
      RISKSCREEN_SINK: postgresql+psycopg://riskscreen:${RISKSCREEN_DB_PASSWORD:-riskscreen}@db:5432/riskscreen
      RISKSCREEN_SINK_SPOOL: /spool
    command: ["--host", "0.0.0.0", "--http-port", "8000", "--grpc-port", "50051"]
    ports:
      - "8000:8000"
      - "50051:50051"
    volumes:
      - spool:/spool
    depends_on:
      db:
        condition: service_healthy
    restart: unless-stopped

  screen:
    build:
      context: .
      dockerfile: deploy/screen.Dockerfile
    image: riskscreen-screen:latest
    environment:
      RISKSCREEN_DB: postgresql+psycopg://riskscreen:${RISKSCREEN_DB_PASSWORD:-riskscreen}@db:5432/riskscreen
    command: ["screen", "/data/recorded_trackfiles", "--out", "/out/ranked.parquet", "--cache-dir", "/out/cache",
              "--workers", "2"]
    volumes:
      - ${RISKSCREEN_DATA:-../shared/data/interaction}:/data:ro
      - screen-out:/out
    depends_on:
      db:
        condition: service_healthy
    restart: "no"

volumes:
  pgdata:
  spool:
  screen-out:
