# The live demo of the two-way loop: a Zenoh router and the five services from one image, configured by environment.
# Surgeon side: surgeon-console (the commands) and patient-estimator (the master is local); patient side:
# patient-robot; network-shaper between them (--profile two-way impairs the commands too).
#   docker compose up --build      (the monitor's report appears in ./tikf-out/compose/report.md)
x-tikf: &tikf
  image: tikf:latest
  restart: unless-stopped
  environment: &env
    TIKF_SESSION: demo
    TIKF_CONNECT: tcp/router:7447

services:
  router:
    <<: *tikf
    build:
      context: .
      dockerfile: deploy/Dockerfile
    command: ["router"]
    environment:
      TIKF_SESSION: demo
      TIKF_LISTEN: tcp/0.0.0.0:7447
    ports:
      - "127.0.0.1:7447:7447"

  network-shaper:
    <<: *tikf
    command: ["network-shaper", "--profile", "paper", "--delay-ms", "7", "--jitter-ms", "5", "--loss", "0.2", "--seed", "0"]
    depends_on: [router]

  patient-robot:
    <<: *tikf
    command: ["patient-robot"]
    depends_on: [router]

  patient-estimator:
    <<: *tikf
    command: ["patient-estimator", "--filter", "tikf", "--watchdog-ms", "100"]
    depends_on: [router]

  monitor:
    <<: *tikf
    command: ["monitor", "--report-dir", "/out", "--no-display"]
    environment:
      <<: *env
    volumes:
      - ./tikf-out/compose:/out
    depends_on: [router]

  surgeon-console:
    <<: *tikf
    # waits 5 s after announcing the trial so that every service has subscribed; plays the trial once
    command: ["surgeon-console", "--lead-s", "5"]
    restart: "no"
    depends_on: [router, network-shaper, patient-robot, patient-estimator, monitor]
