# The PCADS stack in containers:
#   docker compose -f deploy/docker-compose.yml up --build
#
# zenohd (official router image) is the hub; the four Python services are Zenoh
# clients of tcp/zenohd:7447, all from the one image built by deploy/Dockerfile.
# Prometheus scrapes every service, Grafana comes provisioned with the Prometheus
# datasource and the PCADS dashboard. Published ports bind to 127.0.0.1 only: the
# mitm-proxy API can inject attacks and the detector API has no authentication.
#
# Paths below are relative to this file (deploy/). tests/deploy validates this
# file against the compose-spec schema and checks every cross-reference.
name: pcads

x-healthcheck-timing: &healthcheck-timing
  interval: 10s
  timeout: 5s
  retries: 6
  start_period: 20s

x-pcads-service: &pcads-service
  image: pcads-stack:0.1.0
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  init: true
  stop_grace_period: 15s

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    init: true
    command: ["--config", "/etc/zenoh/zenohd.json5"]
    environment:
      RUST_LOG: "z=info"
    volumes:
      - ./zenoh/zenohd.json5:/etc/zenoh/zenohd.json5:ro
    expose:
      - "7447"
    healthcheck:
      <<: *healthcheck-timing
      # REST plugin on loopback (see zenohd.json5): answers once the router runs.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]

  detector:
    <<: *pcads-service
    command:
      - python
      - -m
      - tod_detector
      - --connect
      - tcp/zenohd:7447
      - --zenoh-mode
      - client
      - --api-host
      - 0.0.0.0
      - --api-port
      - "8080"
      - --db
      - /data/alerts.sqlite
      - --log-level
      - INFO
    volumes:
      - detector-data:/data
    ports:
      - "127.0.0.1:8080:8080"
    depends_on:
      zenohd:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck-timing
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=4)"

  mitm-proxy:
    <<: *pcads-service
    command:
      - python
      - -m
      - tod_mitm_proxy
      - --connect
      - tcp/zenohd:7447
      - --zenoh-mode
      - client
      - --api-host
      - 0.0.0.0
      - --api-port
      - "8082"
      - --log-level
      - INFO
    ports:
      - "127.0.0.1:8082:8082"
    depends_on:
      zenohd:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck-timing
      # 503 until the relay is connected to Zenoh; urlopen raises on it.
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8082/readyz', timeout=4)"

  vehicle-sim:
    <<: *pcads-service
    command:
      - python
      - -m
      - tod_vehicle_sim
      - --connect
      - tcp/zenohd:7447
      - --zenoh-mode
      - client
      - --metrics-addr
      - 0.0.0.0
      - --metrics-port
      - "9101"
      - --vehicle
      - van-1:ev4
      - --vehicle
      - van-2:ev1
      # the demo's plant: every van drawn from the fleet distribution (tod demo --plant)
      - --plant
      - spread
      - --log-level
      - INFO
    expose:
      - "9101"
    # Telemetry goes out on telemetry/raw and reaches the others through the relay.
    depends_on:
      zenohd:
        condition: service_healthy
      mitm-proxy:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck-timing
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9101/metrics', timeout=4)"

  operator-sim:
    <<: *pcads-service
    command:
      - python
      - -m
      - tod_operator_sim
      - --connect
      - tcp/zenohd:7447
      - --zenoh-mode
      - client
      - --metrics-addr
      - 0.0.0.0
      - --metrics-port
      - "9102"
      - --mission
      - van-1=seed:11
      - --mission
      - van-2=seed:12
      - --driver-seed
      - van-1=1
      - --driver-seed
      - van-2=2
      # each mission's driver drawn from the calm/aggressive/hesitant profiles, as on the spread plant
      - --driver-profile
      - drawn
      - --log-level
      - INFO
    expose:
      - "9102"
    # Last to start: the detector and the relay see the missions and every command
    # from the first one, and the vehicles are waiting for their missions.
    depends_on:
      zenohd:
        condition: service_healthy
      mitm-proxy:
        condition: service_healthy
      detector:
        condition: service_healthy
      vehicle-sim:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck-timing
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9102/metrics', timeout=4)"

  prometheus:
    image: prom/prometheus:v3.5.0
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    # Started, not healthy: a target that is down shows as up == 0, it must not
    # keep the monitoring from starting.
    depends_on:
      detector:
        condition: service_started
      mitm-proxy:
        condition: service_started
      vehicle-sim:
        condition: service_started
      operator-sim:
        condition: service_started
    healthcheck:
      <<: *healthcheck-timing
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/healthy"]

  grafana:
    image: grafana/grafana:12.1.1
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_ANALYTICS_CHECK_FOR_UPDATES: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/pcads.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck-timing
      # curl ships in both the Alpine and the Ubuntu variants of the image.
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:3000/api/health"]

volumes:
  detector-data:
  prometheus-data:
  grafana-data:
