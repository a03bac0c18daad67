# AirInteraction in containers: the same processes as `make run`, one service each.
#
#   docker compose up                     # one robot, the base station, the UI at http://127.0.0.1:8000
#   docker compose --profile robot2 up    # ... and a second robot with its own link
#   docker compose exec link airint link set --down      # inject link faults (docs/link.md)
#
# Two networks: `robot` (internal: no way out but the link) and `base`. The link emulator is the
# only service on both, so robot and base services reach each other only through it. The robot
# services are zenoh peers (docs/link.md): each listens at its --peers entry, links to the ones
# before it and, through the link, to the base router.
# tests/test_compose.py checks this file against the native topology (no Docker engine needed).

x-airint: &airint
  build: .
  image: airinteraction:latest
  restart: unless-stopped
  environment:
    AIRINT_CONFIG: /config/airint.toml

# Durable state per side (a volume shared across the link would be a second path around it).
x-robot-volumes: &robot-volumes
  volumes:
    - robot-state:/state
    - model-cache:/cache
    - ./shared/airint.toml:/config/airint.toml:ro
x-robot2-volumes: &robot2-volumes
  volumes:
    - robot2-state:/state
    - model-cache:/cache
    - ./shared/airint.toml:/config/airint.toml:ro
x-base-volumes: &base-volumes
  volumes:
    - base-state:/state
    - model-cache:/cache
    - ./shared/airint.toml:/config/airint.toml:ro

services:
  # ---------------------------------------------------------------- robot 1
  camera:
    <<: *airint
    command: ["airint", "robot", "camera", "--robot-id", "robot1", "--mode", "peer", "--link", "link:7448",
              "--peers", "camera=tcp/camera:7451", "filter=tcp/filter:7452", "detector=tcp/detector:7453",
              "--source", "replay"]
    volumes:
      - robot-state:/state
      - model-cache:/cache
      - ./shared/airint.toml:/config/airint.toml:ro
      - ${AIRINT_DATA_DIR:-./data}:/data:ro     # holds aquarium/ (YOLO layout); missing: synthetic stream
    environment:
      AIRINT_CONFIG: /config/airint.toml
      AIRINT_DATASET: /data/aquarium
    networks: [robot]
    healthcheck:
      test: ["CMD", "airint", "health", "camera", "--robot-id", "robot1", "--connect", "tcp/camera:7451"]
      interval: 30s
      timeout: 20s
      retries: 3

  filter:
    <<: [*airint, *robot-volumes]
    command: ["airint", "robot", "filter", "--robot-id", "robot1", "--mode", "peer", "--link", "link:7448",
              "--peers", "camera=tcp/camera:7451", "filter=tcp/filter:7452", "detector=tcp/detector:7453"]
    networks: [robot]
    healthcheck:
      test: ["CMD", "airint", "health", "filter", "--robot-id", "robot1", "--connect", "tcp/filter:7452"]
      interval: 30s
      timeout: 20s
      retries: 3

  detector:
    <<: [*airint, *robot-volumes]
    command: ["airint", "robot", "detector", "--robot-id", "robot1", "--mode", "peer", "--link", "link:7448",
              "--peers", "camera=tcp/camera:7451", "filter=tcp/filter:7452", "detector=tcp/detector:7453"]
    networks: [robot]
    healthcheck:
      test: ["CMD", "airint", "health", "detector", "--robot-id", "robot1", "--connect", "tcp/detector:7453"]
      interval: 30s
      timeout: 20s
      retries: 3

  link:
    <<: *airint
    # control API on the container's networks so the UI's link panel reaches it (a demo emulator)
    command: ["airint", "link", "relay", "--listen", "0.0.0.0:7448", "--upstream", "base-router:7450", "--control", "0.0.0.0:7480"]
    volumes:
      - ./shared/airint.toml:/config/airint.toml:ro
    networks: [robot, base]
    depends_on: [base-router]
    healthcheck:
      test: ["CMD", "airint", "link", "status"]
      interval: 10s
      timeout: 10s
      retries: 3

  # ---------------------------------------------------------------- base station
  base-router:
    <<: [*airint, *base-volumes]
    command: ["airint", "link", "router", "--listen", "tcp/0.0.0.0:7449", "--link", "0.0.0.0:7450"]
    networks: [base]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7449), 2)"]
      interval: 10s
      timeout: 5s
      retries: 3

  inbox:
    <<: [*airint, *base-volumes]
    command: ["airint", "base", "inbox", "--connect", "tcp/base-router:7449"]
    networks: [base]
    depends_on: [base-router]
    healthcheck:
      test: ["CMD", "airint", "health", "inbox", "--robot-id", "base", "--connect", "tcp/base-router:7449"]
      interval: 30s
      timeout: 20s
      retries: 3

  trainer:
    <<: [*airint, *base-volumes]
    command: ["airint", "base", "trainer", "--connect", "tcp/base-router:7449"]
    networks: [base]
    depends_on: [base-router]
    healthcheck:
      test: ["CMD", "airint", "health", "trainer", "--robot-id", "base", "--connect", "tcp/base-router:7449"]
      interval: 30s
      timeout: 20s
      retries: 3

  ui:
    <<: [*airint, *base-volumes]
    # the link panel drives robot1's link; add "--link-control", "robot2=link2:7480" with the robot2 profile
    command: ["airint", "ui", "--host", "0.0.0.0", "--port", "8000", "--connect", "tcp/base-router:7449",
              "--link-control", "robot1=link:7480"]
    networks: [base]
    ports: ["127.0.0.1:8000:8000"]      # published on the host's localhost only
    depends_on: [base-router, inbox]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/status', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3

  # ---------------------------------------------------------------- robot 2 (profile robot2)
  camera2:
    <<: *airint
    profiles: [robot2]
    command: ["airint", "robot", "camera", "--robot-id", "robot2", "--mode", "peer", "--link", "link2:7448",
              "--peers", "camera=tcp/camera2:7451", "filter=tcp/filter2:7452", "detector=tcp/detector2:7453",
              "--source", "replay", "--seed", "1"]
    volumes:
      - robot2-state:/state
      - model-cache:/cache
      - ./shared/airint.toml:/config/airint.toml:ro
      - ${AIRINT_DATA_DIR:-./data}:/data:ro
    environment:
      AIRINT_CONFIG: /config/airint.toml
      AIRINT_DATASET: /data/aquarium
    networks: [robot2]
    healthcheck:
      test: ["CMD", "airint", "health", "camera", "--robot-id", "robot2", "--connect", "tcp/camera2:7451"]
      interval: 30s
      timeout: 20s
      retries: 3

  filter2:
    <<: [*airint, *robot2-volumes]
    profiles: [robot2]
    command: ["airint", "robot", "filter", "--robot-id", "robot2", "--mode", "peer", "--link", "link2:7448",
              "--peers", "camera=tcp/camera2:7451", "filter=tcp/filter2:7452", "detector=tcp/detector2:7453"]
    networks: [robot2]
    healthcheck:
      test: ["CMD", "airint", "health", "filter", "--robot-id", "robot2", "--connect", "tcp/filter2:7452"]
      interval: 30s
      timeout: 20s
      retries: 3

  detector2:
    <<: [*airint, *robot2-volumes]
    profiles: [robot2]
    command: ["airint", "robot", "detector", "--robot-id", "robot2", "--mode", "peer", "--link", "link2:7448",
              "--peers", "camera=tcp/camera2:7451", "filter=tcp/filter2:7452", "detector=tcp/detector2:7453"]
    networks: [robot2]
    healthcheck:
      test: ["CMD", "airint", "health", "detector", "--robot-id", "robot2", "--connect", "tcp/detector2:7453"]
      interval: 30s
      timeout: 20s
      retries: 3

  link2:
    <<: *airint
    profiles: [robot2]
    command: ["airint", "link", "relay", "--listen", "0.0.0.0:7448", "--upstream", "base-router:7450"]
    volumes:
      - ./shared/airint.toml:/config/airint.toml:ro
    networks: [robot2, base]
    depends_on: [base-router]
    healthcheck:
      test: ["CMD", "airint", "link", "status"]
      interval: 10s
      timeout: 10s
      retries: 3

networks:
  robot:
    internal: true
  robot2:
    internal: true
  base: {}

volumes:
  robot-state: {}
  robot2-state: {}
  base-state: {}
  model-cache: {}
