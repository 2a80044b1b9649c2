# The live demo of the two-way loop: a Zenoh router and the five services from one image, configured by environment.
# Surgeon side: surgeon-console (the commands) and patient-estimator (the master is local); patient side:
# patient-robot; network-shaper between them (--profile two-way impairs the commands too).
#   docker compose up --build      (the monitor's report appears in ./tikf-out/compose/report.md)
# Secured: the one-shot `certs` service makes a CA, one certificate per role (SANs DNS:router, IP:127.0.0.1,
# DNS:localhost) and each role's Zenoh file (mutual TLS; the router's with the default-deny ACL) into the `certs`
# volume; every other service starts after it, mounts the volume read-only and dials tls/router:7447. A new volume
# keeps the CA across runs (`docker compose down -v` removes it).
x-tikf: &tikf
  image: tikf:latest
  restart: unless-stopped
  environment: &env
    TIKF_SESSION: demo
    TIKF_CONNECT: tls/router:7447
  volumes:
    - certs:/certs:ro

x-after-certs: &after-certs
  certs:
    condition: service_completed_successfully
  router:
    condition: service_started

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
    ports:
      - "127.0.0.1:7447:7447"
    depends_on:
      certs:
        condition: service_completed_successfully

  network-shaper:
    <<: *tikf
    command: ["network-shaper", "--profile", "paper", "--delay-ms", "7", "--jitter-ms", "5", "--loss", "0.2", "--seed", "0"]
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/network-shaper.json5
    depends_on: *after-certs

  patient-robot:
    <<: *tikf
    command: ["patient-robot"]
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/patient-robot.json5
    depends_on: *after-certs

  patient-estimator:
    <<: *tikf
    command: ["patient-estimator", "--filter", "tikf", "--watchdog-ms", "100"]
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/patient-estimator.json5
    depends_on: *after-certs

  monitor:
    <<: *tikf
    command: ["monitor", "--report-dir", "/out", "--no-display"]
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/monitor.json5
    volumes:
      - certs:/certs:ro
      - ./tikf-out/compose:/out
    depends_on: *after-certs

  surgeon-console:
    <<: *tikf
    # waits 5 s after announcing the trial so that every service has subscribed; plays the trial once
    command: ["surgeon-console", "--lead-s", "5"]
    restart: "no"
    environment:
      <<: *env
      TIKF_ZENOH_CONFIG: /certs/surgeon-console.json5
    depends_on:
      <<: *after-certs
      network-shaper:
        condition: service_started
      patient-robot:
        condition: service_started
      patient-estimator:
        condition: service_started
      monitor:
        condition: service_started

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
        condition: service_started

volumes:
  certs:
