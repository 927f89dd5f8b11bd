# usfnav's secure profile on one Docker host: a learner, a relay and N actors over mutual TLS (deploy/README.md,
# "Containers, compose and Kubernetes"). The actors dial the relay, which links them to the learner. Run from
# the repository root, after
#   usfnav secure init pki --learner-host learner --actors compose-actor
#   usfnav secure add-relay pki compose-relay --host relay
#   mkdir -p runs && export USFNAV_UID=$(id -u) USFNAV_GID=$(id -g)
#   docker compose -f deploy/compose.yaml up --build
# Relative paths are resolved against this file's folder, so ../ is the repository root.
name: usfnav

services:
  learner:
    build: {context: .., target: cpu}
    image: usfnav:0.1.0
    # the host user's uid: the bind-mounted key is 0600 and owned by whoever ran secure init, and the run
    # folder stays theirs
    user: "${USFNAV_UID:-10001}:${USFNAV_GID:-10001}"
    # resume when the run folder holds a checkpoint: a second `up` must continue the run, not overwrite it
    # ($$ is a literal $ for compose, which would read $( as a broken variable)
    entrypoint: [sh, -c]
    command:
      - >-
        exec usfnav learner --secure /pki --listen tls/0.0.0.0:7447
        --agent zhu --scenes /data/scenes --out /runs/zhu --minutes 600
        $$(test -f /runs/zhu/checkpoint.pt && echo --resume)
    # only for actors on other hosts; their certificate check needs this host's name in --learner-host
    ports: ["7447:7447"]
    volumes:
      - ../pki/learner:/pki:ro
      - ../scenes/thesis:/data/scenes:ro
      - ../runs:/runs
    # SIGTERM makes the learner write its checkpoint and summary first
    stop_grace_period: 2m

  # a Zenoh router between the actors and the learner: the learner sends each weights broadcast to it once,
  # and it passes them on to every actor; the actors' updates go back through it
  relay:
    image: usfnav:0.1.0
    user: "${USFNAV_UID:-10001}:${USFNAV_GID:-10001}"
    # run-agnostic: it serves every run of the learner, and reconnects by itself when the learner restarts
    command: [relay, --secure, /pki, --connect, "tls/learner:7447", --listen, "tls/0.0.0.0:7448"]
    volumes:
      - ../pki/relays/compose-relay:/pki:ro
    depends_on: [learner]
    # it runs until it is stopped (exit 0); a crash restarts it, and the actors reconnect to it
    restart: on-failure

  actor:
    image: usfnav:0.1.0
    user: "${USFNAV_UID:-10001}:${USFNAV_GID:-10001}"
    # --replica: the replicas share one certificate, so each takes the name compose-actor.HOST-PID, which
    # that certificate proves; a certificate per replica is impossible in compose (docker compose up --scale)
    command:
      - actor
      - --secure
      - /pki
      - --replica
      - --connect
      - tls/relay:7448
      - --scenes
      - /data/scenes
      - --envs
      - "16"
    volumes:
      - ../pki/actors/compose-actor:/pki:ro
      - ../scenes/thesis:/data/scenes:ro
    # only the start order: actors retry the connection with backoff until the relay listens and the learner
    # answers through it
    depends_on: [relay]
    # an actor ends with 0 when the learner finishes the run; a crash restarts it, and it registers afresh
    restart: on-failure
    deploy:
      replicas: 4
