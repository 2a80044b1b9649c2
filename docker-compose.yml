# The live demo of the two-way loop: a Zenoh router and the five services from one image, configured by environment.
# Surgeon side: surgeon-console (the commands) and patient-estimator (the master is local; both instruments);
# patient side: patient-robot; network-shaper between them, impairing both links (the two-way profile) unless
# TIKF_PROFILE=paper (the feedback alone; compose's own --profile flag chooses services, hence a variable).
#   docker compose up --build      (the monitor's report appears in ./tikf-out/compose/report.md)
#   TIKF_PROFILE=paper docker compose up
#   podman-compose up -d           (README "docker compose": the image built with podman first)
# Secured: the one-shot `certs` service makes a CA, one certificate per role (SANs DNS:router, IP:127.0.0.1,
# DNS:localhost) and each role's Zenoh file (mutual TLS; the router's with the default-deny ACL) into the `certs`
# volume; every other service starts after it, mounts the volume read-only and dials tls/router:7447. A new volume
# keeps the CA across runs (`docker compose down -v` removes it).
# In order: each service's healthcheck is `tikf health <service>` (its liveliness token, which it declares once it
# takes its input), each waits for what it needs to be healthy (`service_healthy`), and the console announces its
# trial only once every service is ready (--wait-for; podman-compose 1.0 ignores depends_on conditions, so this is
# what orders the trial there).
# Published on 127.0.0.1 only: the router (7447, an outside Zenoh client with a certificate of the CA), the
# monitor's dashboard with /metrics and /api/report (8050) and its live Foxglove WebSocket server (8765).
# TIKF_ROUTER_PORT, TIKF_DASHBOARD_PORT, TIKF_FOXGLOVE_PORT and TIKF_OUT (the report folder on the host) change them.
x-tikf: &tikf
  image: tikf:latest
  restart: unless-stopped
  environment: &env
    TIKF_SESSION: demo
    TIKF_CONNECT: tls/router:7447
  volumes:
    - certs:/certs:ro

# `tikf health` asks the router within 2 s; a service is given 120 s to become ready (the estimator compiles its
# kernels first when numba's cache, made in the image, was made on another CPU)
x-health: &health
  interval: 3s
  timeout: 10s
  retries: 3
  start_period: 120s

x-after-router: &after-router
  certs:
    condition: service_completed_successfully
  router:
    condition: service_healthy

services:
  certs:
    <<: *tikf
    restart: "no"
    entrypoint: ["sh", "-ec"]
    # $$ is a literal $ for the shell (compose interpolates ${...} itself); CERTS is where the volume is mounted
    command:
      - >-
        tikf certs make-certs "$$CERTS" DNS:router IP:127.0.0.1 DNS:localhost &&
        tikf certs write-configs "$$CERTS" --listen tls/0.0.0.0:7447 --connect tls/router:7447 --certs "$$CERTS"
    environment:
      CERTS: /certs
    volumes:
      - certs:/certs

  router:
    <<: *tikf
    build:
      context: .
      dockerfile: deploy/Dockerfile
    command: ["router"]
    environment:
      TIKF_SESSION: demo
      TIKF_LISTEN: tls/0.0.0.0:7447
      TIKF_ZENOH_CONFIG: /certs/router.json5
    # asked as the operator role (a client that may read liveliness) through the router's own listener
    healthcheck:
      <<: *health
      test: ["CMD", "tikf", "health", "router", "--zenoh-config", "/certs/operator.json5",
             "--connect", "tls/127.0.0.1:7447"]
    ports:
      - "127.0.0.1:${TIKF_ROUTER_PORT:-7447}:7447"
    depends_on:
      certs:
        condition: service_completed_successfully

  network-shaper:
    <<: *tikf
    command: ["network-shaper", "--delay-ms", "7", "--jitter-ms", "5", "--loss", "0.2", "--seed", "0"]
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/network-shaper.json5
      TIKF_PROFILE: ${TIKF_PROFILE:-two-way}  # two-way: the condition on both links; paper: the feedback alone
    healthcheck:
      <<: *health
      test: ["CMD", "tikf", "health", "network-shaper"]
    depends_on: *after-router

  patient-robot:
    <<: *tikf
    command: ["patient-robot"]
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/patient-robot.json5
    healthcheck:
      <<: *health
      test: ["CMD", "tikf", "health", "patient-robot"]
    depends_on: *after-router

  patient-estimator:
    <<: *tikf
    command: ["patient-estimator", "--filter", "tikf", "--watchdog-ms", "100"]
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/patient-estimator.json5
    healthcheck:
      <<: *health
      test: ["CMD", "tikf", "health", "patient-estimator"]
    depends_on: *after-router

  monitor:
    <<: *tikf
    # the report folder is writable whoever made it on the host (root, say, when compose creates it): started as
    # root, deploy/tikf-writable gives it to user tikf if tikf cannot write it, then runs the monitor as tikf
    user: root
    entrypoint: ["tikf-writable", "/out", "tikf"]
    command: ["monitor", "--report-dir", "/out", "--no-display", "--http", "0.0.0.0:8050", "--foxglove", "0.0.0.0:8765"]
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/monitor.json5
    volumes:
      - certs:/certs:ro
      - ${TIKF_OUT:-./tikf-out/compose}:/out
    ports:
      - "127.0.0.1:${TIKF_DASHBOARD_PORT:-8050}:8050"
      - "127.0.0.1:${TIKF_FOXGLOVE_PORT:-8765}:8765"
    healthcheck:
      <<: *health
      test: ["CMD", "tikf", "health", "monitor"]
    depends_on: *after-router

  surgeon-console:
    <<: *tikf
    # announces the trial once the four services are ready, sample 0 a second later; plays the trial once
    command: ["surgeon-console", "--wait-for", "network-shaper,patient-robot,patient-estimator,monitor",
              "--lead-s", "1"]
    restart: "no"
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/surgeon-console.json5
    healthcheck:
      <<: *health
      test: ["CMD", "tikf", "health", "surgeon-console"]
    depends_on:
      <<: *after-router
      network-shaper:
        condition: service_healthy
      patient-robot:
        condition: service_healthy
      patient-estimator:
        condition: service_healthy
      monitor:
        condition: service_healthy

  # Prometheus beside the demo, only with its profile: `docker compose --profile prometheus up` scrapes the
  # monitor's /metrics (deploy/prometheus.yml: monitor:8050, the monitor's --http) every 5 s; its page on
  # http://127.0.0.1:9090/ (e.g. histogram_quantile(0.99, tikf_feedback_delay_seconds_bucket)).
  prometheus:
    image: docker.io/prom/prometheus:v2.53.3
    profiles: ["prometheus"]
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--storage.tsdb.retention.time=2d"]
    volumes:
      - ./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      monitor:
        condition: service_healthy

  # A Dask cluster for `tikf sweep` and `tikf results`, only with its profile: `docker compose --profile sweep up -d`
  # (podman-compose 1.0 ignores profiles: name them, `podman-compose up -d scheduler worker-1 worker-2`), then on
  # the host `tikf sweep --cluster tcp://127.0.0.1:8786 --data ../shared/jigsaws …` (the same tikf and Dask as the
  # image's). The workers are the tikf image's processes, one thread each; the data goes to them from the client
  # (through the scheduler). TIKF_SCHEDULER_PORT changes the host's port.
  scheduler:
    image: tikf:latest
    profiles: ["sweep"]
    entrypoint: ["dask"]
    command: ["scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    ports:
      - "127.0.0.1:${TIKF_SCHEDULER_PORT:-8786}:8786"

  worker-1: &sweep-worker
    image: tikf:latest
    profiles: ["sweep"]
    entrypoint: ["dask"]
    command: ["worker", "tcp://scheduler:8786", "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
              "--name", "worker-1"]
    depends_on:
      - scheduler

  worker-2:
    <<: *sweep-worker
    command: ["worker", "tcp://scheduler:8786", "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
              "--name", "worker-2"]

volumes:
  certs:
