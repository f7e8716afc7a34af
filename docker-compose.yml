# crossllm as services over one Zenoh router: the topology services/launcher.py starts as local
# processes (`crossllm run` without --in-process), one container per role, one image for all roles.
#
#   docker compose build
#   docker compose up -d && docker compose wait metrics      # the paper's three robots (C4)
#   CROSSLLM_CONFIG=C2 CROSSLLM_RUN_ID=c2-s0 docker compose up -d
#   docker compose down                                      # volumes (results) survive this
#
# Results: the `results` volume, /data/results/<run id>/ (metrics writes the run directory there);
# copy them out with `docker compose cp metrics:/data/results ./runs` while the container exists.
#
# Scaling: the world's roster (from its configuration) defines the slots. robot-1..robot-3 pin
# slots 0..2; `robot` (profile `scale`) claims any free slot, so a roster of N is filled by
#   CROSSLLM_CONFIG_FILE=/config/roster-n5.toml docker compose --profile scale up -d --scale robot=5 robot
# (naming the service starts it with its dependencies, but not the pinned robots), or by the three
# pinned robots plus N - 3 scaled ones: `docker compose --profile scale up -d --scale robot=2`.
# deploy/config/ is mounted read-only at /config in the world container for such files.
#
# Several experiments can share one router: every key expression is under crossllm/<run id>/.
#
# Profile `local-llm` (later): an OpenAI-compatible server (vLLM, llama.cpp, Ollama) as a service,
# with a configuration that sets llm.backend = "http" and llm.endpoint.base_url to it.

name: crossllm

x-crossllm: &crossllm
  image: ${CROSSLLM_IMAGE:-crossllm:latest}
  build:
    context: .
  init: true
  # SIGINT is the services' clean stop (KeyboardInterrupt: the Zenoh session is closed on the way out).
  stop_signal: SIGINT
  restart: on-failure
  depends_on: &after-router
    zenoh:
      condition: service_started

x-env: &env
  CROSSLLM_RUN_ID: ${CROSSLLM_RUN_ID:-paper}
  ZENOH_CONNECT: tcp/zenoh:7447
  CROSSLLM_LOG_LEVEL: ${CROSSLLM_LOG_LEVEL:-INFO}

# What every robot shares; the named robots add ROBOT_SLOT, the scalable one claims a free slot.
x-robot: &robot
  <<: *crossllm
  command: ["serve", "robot"]
  volumes:
    - checkpoints:/data/checkpoints
  depends_on:
    <<: *after-router
    llm-stub:
      condition: service_healthy
    world:
      condition: service_started
    board:
      condition: service_started
    metrics:
      condition: service_started

x-robot-env: &robot-env
  <<: *env
  CHECKPOINT_DIR: /data/checkpoints
  LLM_STUB_URL: http://llm-stub:8000/v1

services:
  zenoh:
    # The official router. Its image guarantees no shell tools (no curl, wget or nc), so there is
    # no healthcheck: the services retry their connection until the router is up.
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
    init: true
    restart: unless-stopped
    environment:
      RUST_LOG: ${ZENOH_LOG:-info}
    expose:
      - "7447"

  llm-stub:
    <<: *crossllm
    command: ["serve", "llm-stub"]
    restart: unless-stopped
    depends_on: {}
    environment:
      STUB_HOST: 0.0.0.0
      STUB_PORT: "8000"
      STUB_SEED: ${STUB_SEED:-0}
      STUB_FAULTS: ${STUB_FAULTS:-}
      STUB_LATENCY_MS: ${STUB_LATENCY_MS:-0}
    expose:
      - "8000"
    # No host port: robots reach it as http://llm-stub:8000/v1. To call it from the host, add
    #   ports: ["127.0.0.1:8000:8000"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s

  world:
    <<: *crossllm
    command: ["serve", "world"]
    environment:
      <<: *env
      # A preset name; empty = the config file's preset, else C4.
      CROSSLLM_CONFIG: ${CROSSLLM_CONFIG:-}
      # A TOML/JSON file, e.g. /config/roster-n5.toml (deploy/config/ on the host); empty = none.
      CROSSLLM_CONFIG_FILE: ${CROSSLLM_CONFIG_FILE:-}
      CROSSLLM_JOIN_TIMEOUT: ${CROSSLLM_JOIN_TIMEOUT:-300}
    volumes:
      - ./deploy/config:/config:ro

  board:
    <<: *crossllm
    command: ["serve", "board"]
    environment:
      <<: *env

  metrics:
    <<: *crossllm
    command: ["serve", "metrics"]
    environment:
      <<: *env
      CROSSLLM_OUT_DIR: /data/results/${CROSSLLM_RUN_ID:-paper}
    volumes:
      - results:/data/results

  robot-1:
    <<: *robot
    environment:
      <<: *robot-env
      ROBOT_SLOT: "0"

  robot-2:
    <<: *robot
    environment:
      <<: *robot-env
      ROBOT_SLOT: "1"

  robot-3:
    <<: *robot
    environment:
      <<: *robot-env
      ROBOT_SLOT: "2"

  robot:
    <<: *robot
    profiles: ["scale"]
    environment:
      <<: *robot-env

volumes:
  checkpoints:
  results:
