# The comix cluster in containers: one learner (a Zenoh router) and two actors (Zenoh clients),
# each its own host on a private network, training Switch.
#
#   bash deploy/build-image.sh                                  # the image (comix:local)
#   docker-compose -f deploy/compose.yaml -p comix up -d        # or `docker compose …`
#   docker-compose -f deploy/compose.yaml -p comix logs -f learner
#   docker-compose -f deploy/compose.yaml -p comix down -v      # -v also drops the runs volume
#
# deploy/demo.sh does all of this with a bounded run and prints the learner's summary.
# Everything a deployment changes is an environment variable read by compose (from the shell
# or an .env file next to this file); nothing is hard-coded in the binary:
#
#   COMIX_IMAGE        image                                 comix:local
#   COMIX_CONFIG       config file inside the image           /configs/switch-thesis.toml
#                      (the thesis values: a light update for the bounded demo; /configs/switch.toml
#                      is the default preset, which reaches the Switch target in 450 k env steps)
#   COMIX_RUN          run name (the bus namespace and runs/<name>; same for every service)
#                                                             switch-compose
#   COMIX_LISTEN       the learner's listen endpoint         quic/0.0.0.0:7447
#   COMIX_LEARNER      the endpoint actors (and health checks) connect to
#                                                             quic/learner:7447
#   COMIX_ENV_STEPS    training budget in env steps           20000 (the learner stops the run)
#   COMIX_ENVS         envs per actor                         4
#   COMIX_WARMUP       env steps in the replay before updates 500
#   COMIX_CHECKPOINT_EVERY  updates between checkpoints       20
#   COMIX_SYSTEM_LOG_MS     system metrics interval (ms)      1000
#   COMIX_WEIGHTS_EVERY     updates between weight broadcasts 2
#   COMIX_EVAL_EPISODES     greedy episodes of the final evaluation  20
#   RUST_LOG           passed through when set (default: info for the comix crates)
#
# Security: the `secrets` service makes the run's CA, certificates and passwords once, into the
# `secrets` volume (`comix secrets --if-missing`); the learner listens on TLS, checks every
# client's certificate and password, and filters what each may send by its access-control list,
# and each process mounts the volume read-only (ARCHITECTURE.md "Security").
#
# Restarts: `restart: on-failure` brings a crashed process back (a run that finished, or a
# container stopped or killed by hand, stays down); the learner always runs with
# --auto-resume, so a restarted learner continues from runs/<name>/checkpoint.bin (its update
# counter continues) and the actors, which retry forever, rejoin it with a new epoch.
# Health: `comix probe` asks the learner's queryable for its latest weights — from inside the
# learner for the learner, and from the actor's own network namespace for an actor (an actor
# is healthy when it can reach its learner).

x-comix-config: &config
  - --config
  - ${COMIX_CONFIG:-/configs/switch-thesis.toml}
  - --set
  - name=${COMIX_RUN:-switch-compose}
  - --set
  - train.env_steps=${COMIX_ENV_STEPS:-20000}
  - --set
  - train.n_envs=${COMIX_ENVS:-4}
  - --set
  - train.replay.warmup_steps=${COMIX_WARMUP:-500}
  - --set
  - train.checkpoint_every=${COMIX_CHECKPOINT_EVERY:-20}
  - --set
  - cluster.system_log_ms=${COMIX_SYSTEM_LOG_MS:-1000}
  - --set
  - cluster.weights_every=${COMIX_WEIGHTS_EVERY:-2}
  - --set
  - eval.every_episodes=0
  - --set
  - eval.episodes=${COMIX_EVAL_EPISODES:-20}

x-actor: &actor
  image: ${COMIX_IMAGE:-comix:local}
  command: *config
  environment:
    - RUST_LOG
  networks: [bus]
  volumes:
    - secrets:/secrets:ro
  depends_on:
    learner:
      condition: service_healthy
  restart: on-failure
  # SIGINT is the clean stop: the actor prints its summary line (env steps, chunks, epochs,
  # weights version, late/missing intents) before it exits.
  stop_signal: SIGINT
  stop_grace_period: 20s
  healthcheck:
    test: ["CMD", "/usr/local/bin/comix", "probe", "--learner", "${COMIX_LEARNER:-quic/learner:7447}", "--secrets", "/secrets", "--set", "name=${COMIX_RUN:-switch-compose}", "--timeout-s", "4"]
    interval: 10s
    timeout: 8s
    retries: 3
    start_period: 10s

services:
  secrets:
    image: ${COMIX_IMAGE:-comix:local}
    entrypoint: ["/usr/local/bin/comix", "secrets", "--out", "/secrets", "--actors", "2", "--host", "learner", "--if-missing"]
    volumes:
      - secrets:/secrets
    network_mode: none

  learner:
    image: ${COMIX_IMAGE:-comix:local}
    hostname: learner
    entrypoint: ["/usr/local/bin/comix", "learner", "--listen", "${COMIX_LISTEN:-quic/0.0.0.0:7447}", "--secrets", "/secrets", "--runs", "/runs", "--auto-resume"]
    command: *config
    environment:
      - RUST_LOG
    volumes:
      - runs:/runs
      - secrets:/secrets:ro
    depends_on:
      secrets:
        condition: service_completed_successfully
    networks: [bus]
    restart: on-failure
    # SIGINT: the learner stops the actors, checkpoints, evaluates and writes summary.json.
    stop_signal: SIGINT
    stop_grace_period: 60s
    healthcheck:
      test: ["CMD", "/usr/local/bin/comix", "probe", "--learner", "quic/127.0.0.1:7447", "--secrets", "/secrets", "--set", "name=${COMIX_RUN:-switch-compose}", "--timeout-s", "3"]
      interval: 5s
      timeout: 6s
      retries: 3
      start_period: 5s

  actor0:
    <<: *actor
    hostname: actor0
    entrypoint: ["/usr/local/bin/comix", "actor", "--id", "0", "--learner", "${COMIX_LEARNER:-quic/learner:7447}", "--secrets", "/secrets"]

  actor1:
    <<: *actor
    hostname: actor1
    entrypoint: ["/usr/local/bin/comix", "actor", "--id", "1", "--learner", "${COMIX_LEARNER:-quic/learner:7447}", "--secrets", "/secrets"]

networks:
  # Private to the project (<project>_bus): the three hosts reach each other by service name
  # and nothing else; `internal` keeps it off the outside world.
  bus:
    driver: bridge
    internal: true

volumes:
  runs: {}
  secrets: {}
