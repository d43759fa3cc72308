# The Flotilla fleet spread over three hosts, each a Docker network of its own, linked by
# one Zenoh router per host (`flotilla router`) on a backbone network:
#
#   host-a: router-a, plant, leader, analysis        (router-a's port published on the host)
#   host-b: router-b, follower-f1, follower-f2
#   host-c: router-c, follower-f3, recorder
#   backbone: router-a, router-b, router-c           (b connects to a; c to a and b)
#
# A peer reaches only its own host's network: it connects to its router and meets its
# host's other peers through it (gossip); what crosses hosts goes router to router, and only
# what a peer on the other side subscribed to. The recorder and the analysis are clients
# of their host's router (x-client-env). Cutting one host off the backbone
# (`docker network disconnect <project>_backbone <router-c>`) stops that host's robots only;
# they rejoin when it is connected again. Build the image first (scripts/build-images.sh).
#
#   docker-compose -f deploy/docker-compose.hosts.yml up -d
#   target/release/flotilla status --pki deploy/pki --fleet demo --zenoh-mode client -e quic/127.0.0.1:7447
#
# Security as in docker-compose.yml: the one-shot `pki` service makes the fleet's PKI with
# an identity per router (`flotilla pki init --router a,b,c`) and gives each container its
# own bundle only. Settings: those of docker-compose.yml, and FLOTILLA_MODE (real-time or
# lockstep), FLOTILLA_TICKS (0: until stopped), FLOTILLA_PAUSED (true: start the clock
# with `flotilla resume`).

x-env: &fleet-env
  FLOTILLA_FLEET: ${FLOTILLA_FLEET:-demo}
  FLOTILLA_SCENARIO: ${FLOTILLA_SCENARIO:-preset:paper-fit}
  FLOTILLA_PKI: /pki
  RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

# The recorder and the analysis are Zenoh clients of their host's router, as in
# docker-compose.yml they are of the plant: the router forwards them every sample it has,
# so what they hold never depends on a link of their own to each robot (a link made by
# gossip that zenoh does not make again once lost).
x-client-env: &client-env
  <<: *fleet-env
  FLOTILLA_ZENOH_MODE: client

x-peer: &peer
  image: ${FLOTILLA_IMAGE:-flotilla:local}
  restart: on-failure
  stop_grace_period: 10s
  # The fleet's links are QUIC (UDP); one given a tls/ endpoint runs on TCP, and a peer whose
  # TCP link is cut must notice within seconds: TCP's default retries would keep a blocked
  # write (and zenoh's close of that link) waiting for about 15 minutes.
  sysctls:
    net.ipv4.tcp_retries2: "3"
  environment: &peer-env
    <<: *fleet-env
    FLOTILLA_LISTEN: quic/0.0.0.0:7447

x-health: &health
  interval: 3s
  timeout: 4s
  retries: 3
  start_period: 10s

services:
  pki:
    image: ${FLOTILLA_IMAGE:-flotilla:local}
    network_mode: none
    restart: "no"
    command: [flotilla, pki, init, --keep, --router, "a,b,c", --out, /pki/fleet, --bundles, /pki/bundles]
    environment:
      FLOTILLA_FLEET: ${FLOTILLA_FLEET:-demo}
      FLOTILLA_SCENARIO: ${FLOTILLA_SCENARIO:-preset:paper-fit}
    volumes:
      - pki:/pki/fleet
      - pki-router-a:/pki/bundles/router-a
      - pki-router-b:/pki/bundles/router-b
      - pki-router-c:/pki/bundles/router-c
      - pki-plant:/pki/bundles/plant-plant
      - pki-leader:/pki/bundles/leader-leader
      - pki-follower-f1:/pki/bundles/follower-f1
      - pki-follower-f2:/pki/bundles/follower-f2
      - pki-follower-f3:/pki/bundles/follower-f3
      - pki-recorder:/pki/bundles/recorder-recorder
      - pki-analysis:/pki/bundles/analysis-analysis
      - ${FLOTILLA_OPERATOR_PKI:-./pki}:/pki/bundles/operator-operator

  router-a:
    <<: *peer
    hostname: router-a
    networks: [host-a, backbone]
    command: [flotilla, router, --id, a]
    depends_on:
      pki: { condition: service_completed_successfully }
    volumes:
      - pki-router-a:/pki:ro
    # Host tools join as Zenoh clients through host a's router.
    ports:
      - "127.0.0.1:${FLOTILLA_PORT:-7447}:7447/udp"
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, router/a, -e, quic/127.0.0.1:7447]

  router-b:
    <<: *peer
    hostname: router-b
    networks: [host-b, backbone]
    command: [flotilla, router, --id, b]
    environment:
      <<: *peer-env
      FLOTILLA_CONNECT: quic/router-a:7447
    depends_on:
      router-a: { condition: service_healthy }
    volumes:
      - pki-router-b:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, router/b, -e, quic/127.0.0.1:7447]

  router-c:
    <<: *peer
    hostname: router-c
    networks: [host-c, backbone]
    command: [flotilla, router, --id, c]
    environment:
      <<: *peer-env
      FLOTILLA_CONNECT: quic/router-a:7447,quic/router-b:7447
    depends_on:
      router-b: { condition: service_healthy }
    volumes:
      - pki-router-c:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, router/c, -e, quic/127.0.0.1:7447]

  plant:
    <<: *peer
    hostname: plant
    networks: [host-a]
    # Its clock starts once the leader, every follower and the recorder are live, wherever
    # their hosts are, so the recording starts at tick 0.
    command: [flotilla-plant, --expect-recorders, "1"]
    environment:
      <<: *peer-env
      FLOTILLA_CONNECT: quic/router-a:7447
      FLOTILLA_MODE: ${FLOTILLA_MODE:-real-time}
      FLOTILLA_TICKS: ${FLOTILLA_TICKS:-0}
      # true: the clock waits for `control/resume` (a lockstep run started once the
      # peers' links to each other have settled).
      FLOTILLA_PAUSED: ${FLOTILLA_PAUSED:-false}
    depends_on:
      router-c: { condition: service_healthy }
    volumes:
      - pki-plant:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, plant/plant, -e, quic/127.0.0.1:7447]

  leader:
    <<: *peer
    hostname: leader
    networks: [host-a]
    command: [flotilla-leader]
    environment:
      <<: *peer-env
      FLOTILLA_CONNECT: quic/router-a:7447
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-leader:/pki:ro

  analysis:
    <<: *peer
    hostname: analysis
    networks: [host-a]
    command: [flotilla-analysis, serve]
    environment:
      <<: *client-env
      FLOTILLA_CONNECT: quic/router-a:7447
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-analysis:/pki:ro

  follower-f1:
    <<: *peer
    hostname: follower-f1
    networks: [host-b]
    command: [flotilla-follower, --id, f1]
    environment:
      <<: *peer-env
      FLOTILLA_CONNECT: quic/router-b:7447
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-follower-f1:/pki:ro

  follower-f2:
    <<: *peer
    hostname: follower-f2
    networks: [host-b]
    command: [flotilla-follower, --id, f2]
    environment:
      <<: *peer-env
      FLOTILLA_CONNECT: quic/router-b:7447
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-follower-f2:/pki:ro

  follower-f3:
    <<: *peer
    hostname: follower-f3
    networks: [host-c]
    command: [flotilla-follower, --id, f3]
    environment:
      <<: *peer-env
      FLOTILLA_CONNECT: quic/router-c:7447
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-follower-f3:/pki:ro

  recorder:
    <<: *peer
    hostname: recorder
    networks: [host-c]
    # Rotated as in docker-compose.yml: a new file every FLOTILLA_ROTATE_SECONDS of log time
    # (default 10 min) or FLOTILLA_ROTATE_MIB (default 256), whichever comes first.
    command:
      - flotilla-recorder
      - record
      - --out
      - /recordings
      - --rotate-seconds
      - "${FLOTILLA_ROTATE_SECONDS:-600}"
      - --rotate-mib
      - "${FLOTILLA_ROTATE_MIB:-256}"
    environment:
      <<: *client-env
      FLOTILLA_CONNECT: quic/router-c:7447
    depends_on:
      plant: { condition: service_healthy }
    stop_grace_period: 30s
    volumes:
      - ${FLOTILLA_RECORD_DIR:-./recordings}:/recordings
      - pki-recorder:/pki:ro

networks:
  host-a:
  host-b:
  host-c:
  backbone:

volumes:
  pki:
  pki-router-a:
  pki-router-b:
  pki-router-c:
  pki-plant:
  pki-leader:
  pki-follower-f1:
  pki-follower-f2:
  pki-follower-f3:
  pki-recorder:
  pki-analysis:
