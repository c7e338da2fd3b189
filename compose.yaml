# One replica with Docker Compose: docker compose up --build  (docs/deploy.md)
services:
  llgd:
    build: .
    image: llgd:0.1.0
    ports:
      - "8000:8000"
    environment:
      LLGD_THREADS: "1"
      LLGD_MAX_CONCURRENCY: "2"
      LLGD_DRAIN_SECONDS: "1"
      LLGD_GRACE_SECONDS: "20"
      # LLGD_API_KEY: change-me   # then send "Authorization: Bearer change-me"
    cpus: 2  # = LLGD_THREADS x LLGD_MAX_CONCURRENCY
    mem_limit: 768m
    read_only: true
    # The image's HEALTHCHECK, repeated so that `docker compose ps` shows it with these timings.
    healthcheck:
      test: ["CMD", "python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('LLGD_PORT', '8000') + '/healthz', timeout=4)"]
      interval: 15s
      timeout: 5s
      start_period: 60s
      retries: 3
    # Docker's default is 10 s; the service drains for LLGD_DRAIN_SECONDS, then lets
    # requests in flight finish within LLGD_GRACE_SECONDS.
    stop_grace_period: 25s
    restart: unless-stopped
