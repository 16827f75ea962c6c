# Test override (make docker-test): everything it starts is on the host network, loopback only -- no Docker
# bridge.  Two replicas on two loopback ports, nginx in front with nginx.conf rendered for them by
# docker/render_nginx.py (DRAPE_TEST_NGINX_CONF).
#   docker-compose -f docker/compose.yaml -f docker/compose.test.yaml up -d --no-build
services:
  drape:
    network_mode: host
    deploy:
      replicas: 1
    command: ["--host", "127.0.0.1", "--port", "${DRAPE_TEST_PORT_A:-18181}"]
    environment:
      DRAPE_THREADS: "1"
      DRAPE_DRAIN_S: "2"
      DRAPE_PRECISION: fp32  # the golden response is the fp32 reference (auto is bf16 in an OpenVINO image on AMX)
    healthcheck:
      interval: 2s
      retries: 30
  drape-b:
    image: ${DRAPE_IMAGE:-drape:latest}
    network_mode: host
    command: ["--host", "127.0.0.1", "--port", "${DRAPE_TEST_PORT_B:-18182}"]
    environment:
      DRAPE_THREADS: "1"
      DRAPE_DRAIN_S: "2"
      DRAPE_PRECISION: fp32
      DRAPE_LOG_FORMAT: json
    healthcheck:
      test: ["CMD", "python3", "/opt/drape/healthcheck.py"]
      interval: 2s
      timeout: 3s
      retries: 30
      start_period: 60s
    stop_grace_period: 45s
  # The base nginx publishes a host port, which host networking cannot have (docker-compose 1.x
  # refuses the pair, and an override cannot remove a port): it is put in a profile that the test
  # never starts, and nginx-host takes its place.  Host network for it too: a service left on the
  # default network, started or not, makes compose create that (bridge) network.
  nginx:
    profiles: ["published-port"]
    network_mode: host
  nginx-host:
    image: ${DRAPE_NGINX_IMAGE:-drape-test-nginx}
    network_mode: host
    volumes:
      - ${DRAPE_TEST_NGINX_CONF:-./nginx.conf}:/etc/nginx/nginx.conf:ro
    depends_on:
      drape:
        condition: service_healthy
      drape-b:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:${DRAPE_TEST_PORT_LB:-18180}/nginx-health', timeout=2)"]
      interval: 2s
      timeout: 3s
      retries: 15
    stop_grace_period: 45s
