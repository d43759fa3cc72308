# The Flotilla fleet as one container per Zenoh peer on one Docker network, as it would be
# spread over real robots. Build the image first (no registry is needed or used):
#
#   scripts/build-images.sh
#   docker-compose -f deploy/docker-compose.yml up -d      # or: docker compose …
#
# Security. Every link is mutual TLS (over QUIC) with certificates of the fleet's own CA, and every
# peer enforces the fleet's access-control policy (README: "Security"). The one-shot `pki`
# service makes them on the first `up` (`flotilla pki init --keep`: later `up`s keep them)
# into the volume `pki`, which only it mounts, and gives each service a volume with its
# own bundle only: the CA's certificate, its certificate and key, the policy. The
# operator's bundle goes to the host folder FLOTILLA_OPERATOR_PKI (default deploy/pki;
# make it first, `mkdir -p deploy/pki`, so that its files are yours and not root's).
#
# Topology. Docker networks carry no multicast, so every endpoint is explicit: the plant
# listens on quic/0.0.0.0:7447 (the container's own interfaces: the fleet's network only);
# the leader and the followers connect to quic/plant:7447 and listen on their own port
# 7447, and Zenoh's gossip (through the plant) connects those peers to each other, so
# their samples go peer to peer. The recorder, the analysis and the live view are Zenoh
# clients of the plant (below: x-client-env): they receive every sample the plant does. The plant's port is published on the host's loopback only (FLOTILLA_PORT,
# default 7447): host tools join as Zenoh *clients* through it, with the operator's bundle,
#   flotilla formation set --shape line --spacing 0.3 --pki deploy/pki \
#       --zenoh-mode client -e quic/127.0.0.1:7447
# or any stock Zenoh client in client mode with the same TLS files (README: Python).
#
# Settings (environment or deploy/.env): FLOTILLA_IMAGE, FLOTILLA_FLEET, FLOTILLA_SCENARIO
# (a preset, or a file under /etc/flotilla/scenarios), FLOTILLA_PORT, FLOTILLA_RECORD_DIR
# (host folder of the MCAP files, default deploy/recordings), FLOTILLA_ROTATE_SECONDS and
# FLOTILLA_ROTATE_MIB (the recorder starts a new file after 600 s or 256 MiB),
# FLOTILLA_OPERATOR_PKI, RUST_LOG. More followers: deploy/docker-compose.six.yml (README: "More followers").

x-env: &fleet-env
  FLOTILLA_FLEET: ${FLOTILLA_FLEET:-demo}
  FLOTILLA_SCENARIO: ${FLOTILLA_SCENARIO:-preset:paper-fit}
  FLOTILLA_CONNECT: quic/plant:7447
  # This service's own bundle, from its own volume (read-only).
  FLOTILLA_PKI: /pki
  RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

# The recorder, the analysis and the live view take the fleet's samples as Zenoh clients
# of the plant: the plant forwards them every sample it receives, so what they hold never
# depends on links between peers. As peers they needed a link of their own to each robot,
# made by gossip. The soak found one such link lost and not made again for 45 s after a
# starved link (zenoh dials again only what it opened through --connect), while the plant
# still had that robot: 4 491 ticks of its commands and errors missing from the recording.
# A client has one link, to the plant, which zenoh redials whenever it closes.
x-client-env: &client-env
  <<: *fleet-env
  FLOTILLA_ZENOH_MODE: client

x-peer: &peer
  image: ${FLOTILLA_IMAGE:-flotilla:local}
  networks: [fleet]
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
  # Makes the fleet's PKI once and hands out the bundles; exits 0. No network: it needs none.
  pki:
    image: ${FLOTILLA_IMAGE:-flotilla:local}
    network_mode: none
    restart: "no"
    command: [flotilla, pki, init, --keep, --out, /pki/fleet, --bundles, /pki/bundles]
    environment:
      FLOTILLA_FLEET: ${FLOTILLA_FLEET:-demo}
      FLOTILLA_SCENARIO: ${FLOTILLA_SCENARIO:-preset:paper-fit}
    volumes:
      - pki:/pki/fleet
      - pki-plant:/pki/bundles/plant-plant
      - pki-leader:/pki/bundles/leader-leader
      - pki-follower-f1:/pki/bundles/follower-f1
      - pki-follower-f2:/pki/bundles/follower-f2
      - pki-follower-f3:/pki/bundles/follower-f3
      - pki-recorder:/pki/bundles/recorder-recorder
      - pki-analysis:/pki/bundles/analysis-analysis
      - pki-live:/pki/bundles/live-live
      - ${FLOTILLA_OPERATOR_PKI:-./pki}:/pki/bundles/operator-operator

  plant:
    <<: *peer
    hostname: plant
    # The plant is the hub everyone connects to; it connects to no one. Its liveliness (the
    # healthcheck) comes first; its clock starts only once the leader, every follower of
    # the scenario and the recorder are live, so the recording starts at tick 0.
    command: [flotilla-plant, --mode, real-time, --ticks, "0", --expect-recorders, "1"]
    environment:
      FLOTILLA_FLEET: ${FLOTILLA_FLEET:-demo}
      FLOTILLA_SCENARIO: ${FLOTILLA_SCENARIO:-preset:paper-fit}
      FLOTILLA_LISTEN: quic/0.0.0.0:7447
      FLOTILLA_PKI: /pki
      RUST_LOG: ${RUST_LOG:-info,zenoh=warn}
    depends_on:
      pki: { condition: service_completed_successfully }
    volumes:
      - pki-plant:/pki:ro
    ports:
      - "127.0.0.1:${FLOTILLA_PORT:-7447}:7447/udp"
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, plant/plant, -e, quic/127.0.0.1:7447]

  leader:
    <<: *peer
    hostname: leader
    command: [flotilla-leader]
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-leader:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, leader/leader, -e, quic/127.0.0.1:7447]

  follower-f1:
    <<: *peer
    hostname: follower-f1
    command: [flotilla-follower, --id, f1]
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-follower-f1:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, follower/f1, -e, quic/127.0.0.1:7447]

  follower-f2:
    <<: *peer
    hostname: follower-f2
    command: [flotilla-follower, --id, f2]
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-follower-f2:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, follower/f2, -e, quic/127.0.0.1:7447]

  follower-f3:
    <<: *peer
    hostname: follower-f3
    command: [flotilla-follower, --id, f3]
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-follower-f3:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, follower/f3, -e, quic/127.0.0.1:7447]

  recorder:
    <<: *peer
    hostname: recorder
    # A new file every FLOTILLA_ROTATE_SECONDS of log time (default 10 min, about 65 MB for
    # the paper's fleet) or FLOTILLA_ROTATE_MIB (default 256), whichever comes first: the
    # fleet runs until taken down, and no file may grow without bound. Each file is complete
    # on its own (metadata, scenario, gap counts).
    command:
      - flotilla-recorder
      - record
      - --out
      - /recordings
      - --rotate-seconds
      - "${FLOTILLA_ROTATE_SECONDS:-600}"
      - --rotate-mib
      - "${FLOTILLA_ROTATE_MIB:-256}"
    environment: *client-env
    depends_on:
      plant: { condition: service_healthy }
    # SIGTERM finishes the file (footer, index, gap counts); give it time to.
    stop_grace_period: 30s
    volumes:
      - ${FLOTILLA_RECORD_DIR:-./recordings}:/recordings
      - pki-recorder:/pki:ro
    # A client listens on nothing: asked through the plant, which holds its token.
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, recorder/recorder, -e, quic/plant:7447]

  analysis:
    <<: *peer
    hostname: analysis
    command: [flotilla-analysis, serve]
    environment: *client-env
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-analysis:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, analysis/analysis, -e, quic/plant:7447]

  # The fleet live in the Foxglove app: Open connection → Foxglove WebSocket →
  # ws://127.0.0.1:8765 on the host (FLOTILLA_LIVE_PORT). Published on the host's loopback
  # only: whoever reaches the port changes the formation and stops the fleet with this
  # peer's rights (README: "Live view").
  live:
    <<: *peer
    hostname: live
    command: [flotilla-live, --bind, "0.0.0.0:8765"]
    environment: *client-env
    depends_on:
      plant: { condition: service_healthy }
    volumes:
      - pki-live:/pki:ro
    ports:
      - "127.0.0.1:${FLOTILLA_LIVE_PORT:-8765}:8765"
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, live/live, -e, quic/plant:7447]

networks:
  fleet:
    driver: bridge

volumes:
  pki:
  pki-plant:
  pki-leader:
  pki-follower-f1:
  pki-follower-f2:
  pki-follower-f3:
  pki-recorder:
  pki-analysis:
  pki-live:
