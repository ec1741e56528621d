# swarm-planner service. Build context is the repo root (the folder above this file).
#   docker compose -f docker/compose.yaml up -d --build          (registry machine: python:3.11-slim base)
#   podman-compose -f docker/compose.yaml up -d                  (this machine: build the image first with
#                                                                 docker/container-test.sh or the README command)
# Only loopback is published. PLANNER_API_KEY is passed through from the caller's environment when set.
name: swarm-planner

services:
  planner:
    image: ${PLANNER_IMAGE:-swarm-planner:local}
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    ports:
      - "127.0.0.1:${PLANNER_HOST_PORT:-8000}:8000"
    environment:
      - PLANNER_HOST=0.0.0.0
      - PLANNER_PORT=8000
      - PLANNER_WORKERS=${PLANNER_WORKERS:-2}
      - PLANNER_QUEUE_SIZE=${PLANNER_QUEUE_SIZE:-64}
      - PLANNER_STORE_PATH=/data/jobs.sqlite
      - PLANNER_RESULT_TTL_S=${PLANNER_RESULT_TTL_S:-3600}
      - PLANNER_MAX_AGENTS=${PLANNER_MAX_AGENTS:-50}
      - PLANNER_MAX_HORIZON=${PLANNER_MAX_HORIZON:-400}
      - PLANNER_MAX_BODY_BYTES=${PLANNER_MAX_BODY_BYTES:-1000000}
      - PLANNER_API_KEY           # no value: passed through only when set in the caller's environment
    volumes:
      - planner-data:/data        # sqlite job store survives restarts / image upgrades
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    healthcheck:
      # shell form (CMD-SHELL): podman-compose 1.0.3 mangles the exec-array form
      test: ["CMD-SHELL", "python -c \"import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)\""]
      interval: 15s
      timeout: 5s
      start_period: 60s
      retries: 3
    stop_grace_period: 10s
    restart: unless-stopped

volumes:
  planner-data: {}
