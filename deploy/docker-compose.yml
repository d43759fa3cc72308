# The Flotilla fleet as one container per Zenoh peer on one Docker network, as it would be
# spread over real robots. Build the image first (no registry is needed or used):
#
#   scripts/build-images.sh
#   docker-compose -f deploy/docker-compose.yml up -d      # or: docker compose …
#
# Topology. Docker networks carry no multicast, so every endpoint is explicit: the plant
# listens on tcp/0.0.0.0:7447; every other peer connects to tcp/plant:7447 and listens on
# its own tcp/0.0.0.0:7447, and Zenoh's gossip (through the plant) connects the peers to
# each other, so samples go peer to peer. The plant's port is published on the host's
# loopback (FLOTILLA_PORT, default 7447): host tools join as Zenoh *clients* through it,
#   flotilla formation set --shape line --spacing 0.3 --zenoh-mode client -e tcp/127.0.0.1:7447
# or any stock Zenoh client in client mode (Python: eclipse-zenoh).
#
# Settings (environment or deploy/.env): FLOTILLA_IMAGE, FLOTILLA_FLEET, FLOTILLA_SCENARIO
# (a preset, or a file under /etc/flotilla/scenarios), FLOTILLA_PORT, FLOTILLA_RECORD_DIR
# (host folder of the MCAP files, default deploy/recordings), RUST_LOG.
# More followers: deploy/docker-compose.six.yml (README: "More followers").

x-peer: &peer
  image: ${FLOTILLA_IMAGE:-flotilla:local}
  networks: [fleet]
  restart: on-failure
  stop_grace_period: 10s
  environment:
    FLOTILLA_FLEET: ${FLOTILLA_FLEET:-demo}
    FLOTILLA_SCENARIO: ${FLOTILLA_SCENARIO:-preset:paper-fit}
    FLOTILLA_CONNECT: tcp/plant:7447
    FLOTILLA_LISTEN: tcp/0.0.0.0:7447
    # Plain TCP for now: the compose fleet is not yet given a PKI (issue 11 in progress;
    # `flotilla up` runs secured). Each peer logs a warning saying so.
    FLOTILLA_INSECURE: "true"
    RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

x-health: &health
  interval: 3s
  timeout: 4s
  retries: 3
  start_period: 10s

services:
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
      FLOTILLA_LISTEN: tcp/0.0.0.0:7447
      FLOTILLA_INSECURE: "true"
      RUST_LOG: ${RUST_LOG:-info,zenoh=warn}
    ports:
      - "127.0.0.1:${FLOTILLA_PORT:-7447}:7447"
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, plant/plant, -e, tcp/127.0.0.1:7447]

  leader:
    <<: *peer
    hostname: leader
    command: [flotilla-leader]
    depends_on:
      plant: { condition: service_healthy }
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, leader/leader, -e, tcp/127.0.0.1:7447]

  follower-f1:
    <<: *peer
    hostname: follower-f1
    command: [flotilla-follower, --id, f1]
    depends_on:
      plant: { condition: service_healthy }
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, follower/f1, -e, tcp/127.0.0.1:7447]

  follower-f2:
    <<: *peer
    hostname: follower-f2
    command: [flotilla-follower, --id, f2]
    depends_on:
      plant: { condition: service_healthy }
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, follower/f2, -e, tcp/127.0.0.1:7447]

  follower-f3:
    <<: *peer
    hostname: follower-f3
    command: [flotilla-follower, --id, f3]
    depends_on:
      plant: { condition: service_healthy }
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, follower/f3, -e, tcp/127.0.0.1:7447]

  recorder:
    <<: *peer
    hostname: recorder
    command: [flotilla-recorder, record, --out, /recordings]
    depends_on:
      plant: { condition: service_healthy }
    # SIGTERM finishes the file (footer, index, gap counts); give it time to.
    stop_grace_period: 30s
    volumes:
      - ${FLOTILLA_RECORD_DIR:-./recordings}:/recordings
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, recorder/recorder, -e, tcp/127.0.0.1:7447]

  analysis:
    <<: *peer
    hostname: analysis
    command: [flotilla-analysis, serve]
    depends_on:
      plant: { condition: service_healthy }
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, analysis/analysis, -e, tcp/127.0.0.1:7447]

networks:
  fleet:
    driver: bridge
