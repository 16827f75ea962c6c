# drape behind nginx:  docker compose -f docker/compose.yaml up -d   ->  http://localhost:8080
# Scale:  docker compose -f docker/compose.yaml up -d --scale drape=4   (nginx finds new replicas via
# Docker's DNS).  GPU: add -f docker/compose.gpu.yaml.  A custom bundle: docs/DEPLOY.md.
services:
  drape:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: runtime
      args:
        BASE_IMAGE: ${DRAPE_BASE_IMAGE:-python:3.11-slim}
        OPENVINO: ${DRAPE_OPENVINO:-auto}       # auto: + OpenVINO on x86 (the fast path); 0: ONNX Runtime only
    image: ${DRAPE_IMAGE:-drape:latest}
    # No host port: with several replicas only nginx is published.
    expose:
      - "8000"
    environment:
      DRAPE_THREADS: ${DRAPE_THREADS:-2}        # = the CPU limit below: one worker, one lane, 2 intra-op threads
      DRAPE_MAX_IN_FLIGHT: ${DRAPE_MAX_IN_FLIGHT:-4}
      DRAPE_DRAIN_S: ${DRAPE_DRAIN_S:-5}        # not-ready this long after SIGTERM, then finish in-flight requests
      DRAPE_API_KEY: ${DRAPE_API_KEY:-}
      DRAPE_LOG_FORMAT: json
    deploy:
      replicas: ${DRAPE_REPLICAS:-2}
      resources:
        limits:
          cpus: "2"
          memory: 2g
    healthcheck:
      test: ["CMD", "python3", "/opt/drape/healthcheck.py"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
    # Longer than drain (5 s) + the longest request (a queued batch: well under 30 s); then SIGKILL.
    stop_grace_period: 45s
    restart: unless-stopped

  nginx:
    image: ${DRAPE_NGINX_IMAGE:-nginx:1.28-alpine}   # >= 1.27.3: "resolve" on upstream servers
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "${DRAPE_HTTP_PORT:-8080}:8080"
    depends_on:
      drape:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8080/nginx-health"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s
    stop_grace_period: 45s
    restart: unless-stopped
