# docker compose -f docker/compose.yml up --build            the app, SQLite in its data volume
# BONEDRILL_DATABASE_URL=postgresql+psycopg://bonedrill:bonedrill@db:5432/bonedrill \
#   docker compose -f docker/compose.yml --profile postgres up --build   ... on PostgreSQL
# See docker/README.md.
name: bonedrill

services:
  app:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: bonedrill:latest
    environment:
      # Passed through when set on the host; unset, the app generates a token and logs it.
      - BONEDRILL_TOKEN
      # Unset: SQLite in the data volume. With the postgres profile, point it at "db".
      - BONEDRILL_DATABASE_URL
      - BONEDRILL_MAX_UPLOAD_MB
      - BONEDRILL_DEMO
    ports:
      # Published on the host's loopback only; change to "8000:8000" to reach it from others.
      - "127.0.0.1:8000:8000"
    volumes:
      - bonedrill-data:/data
    depends_on:
      db:
        condition: service_healthy
        required: false
    restart: unless-stopped

  db:
    image: postgres:16-bookworm
    profiles: ["postgres"]
    environment:
      POSTGRES_USER: bonedrill
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-bonedrill}
      POSTGRES_DB: bonedrill
    volumes:
      - bonedrill-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U bonedrill -d bonedrill"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

volumes:
  bonedrill-data:
  bonedrill-pg:
