# The PCADS stack in containers:
#   docker compose -f deploy/docker-compose.yml up --build
#
# zenohd (official router image) is the hub; the four Python services are Zenoh
# clients of tls/zenohd:7447 (mutual TLS: each presents its role's certificate, and
# the router's access control grants by it), all from the one image built by
# deploy/Dockerfile. Prometheus scrapes every service, Grafana comes provisioned with
# the Prometheus datasource and the PCADS dashboard. Published ports bind to 127.0.0.1
# only. REST writes (arming attacks on the mitm-proxy) need the service's bearer token.
#
# Secrets, created once into deploy/secrets/ (git-ignored; see README.md):
#   make certs                                     # CA, router + role certificates, REST tokens
#   tod keys generate --out deploy/secrets/tod-keys.json   # the SecOC key file
#   export GRAFANA_ADMIN_PASSWORD=...              # compose refuses to start without it
#
# Paths below are relative to this file (deploy/). tests/deploy validates this
# file against the compose-spec schema and checks every cross-reference.
name: pcads

x-healthcheck-timing: &healthcheck-timing
  interval: 10s
  timeout: 5s
  retries: 6
  start_period: 20s

# Every Python service: the SecOC key file and the Zenoh CA; its own certificate is
# added per service (TOD_ZENOH_TLS_* are read by tod_common.zenoh_io.make_config).
x-pcads-env: &pcads-env
  TOD_KEYS_FILE: /run/secrets/tod-keys.json
  TOD_ZENOH_TLS_CA: /run/secrets/zenoh-ca.crt
  TOD_ZENOH_TLS_CERT: /run/secrets/zenoh-client.crt
  TOD_ZENOH_TLS_KEY: /run/secrets/zenoh-client.key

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
    secrets:
      - source: zenoh-ca
        target: zenoh-ca.crt
      - source: zenoh-router-cert
        target: zenoh-router.crt
      - source: zenoh-router-key
        target: zenoh-router.key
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
      - tls/zenohd:7447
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
    environment:
      <<: *pcads-env
      TOD_DETECTOR_TOKEN_FILE: /run/secrets/detector-token
    secrets:
      - source: tod-keys
        target: tod-keys.json
      - source: zenoh-ca
        target: zenoh-ca.crt
      - source: zenoh-detector-cert
        target: zenoh-client.crt
      - source: zenoh-detector-key
        target: zenoh-client.key
      - source: detector-token
        target: detector-token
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
      - tls/zenohd:7447
      - --zenoh-mode
      - client
      - --api-host
      - 0.0.0.0
      - --api-port
      - "8082"
      - --log-level
      - INFO
    environment:
      <<: *pcads-env
      TOD_MITM_TOKEN_FILE: /run/secrets/mitm-token
    secrets:
      - source: tod-keys
        target: tod-keys.json
      - source: zenoh-ca
        target: zenoh-ca.crt
      - source: zenoh-mitm-cert
        target: zenoh-client.crt
      - source: zenoh-mitm-key
        target: zenoh-client.key
      - source: mitm-token
        target: mitm-token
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
      - tls/zenohd:7447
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
    environment:
      <<: *pcads-env
    secrets:
      - source: tod-keys
        target: tod-keys.json
      - source: zenoh-ca
        target: zenoh-ca.crt
      - source: zenoh-vehicle-cert
        target: zenoh-client.crt
      - source: zenoh-vehicle-key
        target: zenoh-client.key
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
      - tls/zenohd:7447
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
    environment:
      <<: *pcads-env
    secrets:
      - source: tod-keys
        target: tod-keys.json
      - source: zenoh-ca
        target: zenoh-ca.crt
      - source: zenoh-operator-cert
        target: zenoh-client.crt
      - source: zenoh-operator-key
        target: zenoh-client.key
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
      - ./prometheus/rules.yml:/etc/prometheus/rules.yml:ro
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
      # no default: a stack must not come up with admin/admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD (Grafana admin password)}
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

# Files under deploy/secrets/ (make certs; tod keys generate). Compose bind-mounts them
# read-only at /run/secrets/<target> with their host owner and mode (it cannot remap
# them): the services run as uid 10001, see README.md for making the 0600 keys readable.
secrets:
  zenoh-ca:
    file: ./secrets/ca.crt
  zenoh-router-cert:
    file: ./secrets/router.crt
  zenoh-router-key:
    file: ./secrets/router.key
  zenoh-operator-cert:
    file: ./secrets/operator.crt
  zenoh-operator-key:
    file: ./secrets/operator.key
  zenoh-vehicle-cert:
    file: ./secrets/vehicle.crt
  zenoh-vehicle-key:
    file: ./secrets/vehicle.key
  zenoh-mitm-cert:
    file: ./secrets/mitm.crt
  zenoh-mitm-key:
    file: ./secrets/mitm.key
  zenoh-detector-cert:
    file: ./secrets/detector.crt
  zenoh-detector-key:
    file: ./secrets/detector.key
  tod-keys:
    file: ./secrets/tod-keys.json
  mitm-token:
    file: ./secrets/mitm-token
  detector-token:
    file: ./secrets/detector-token

volumes:
  detector-data:
  prometheus-data:
  grafana-data:
