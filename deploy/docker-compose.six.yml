# Six followers instead of three: the fleet-six scenario (two wedges, f4-f6 following
# f1-f3) and three more follower containers. Use it on top of the main file:
#
#   docker-compose -f deploy/docker-compose.yml -f deploy/docker-compose.six.yml up -d
#
# Any number of followers works the same way: a scenario whose [formation] lists them
# (mounted into the containers, or baked into the image under /etc/flotilla/scenarios/)
# and one `follower-<id>` service per follower, as below.

x-six: &six
  FLOTILLA_SCENARIO: /etc/flotilla/scenarios/fleet-six.toml

x-follower: &follower
  image: ${FLOTILLA_IMAGE:-flotilla:local}
  networks: [fleet]
  restart: on-failure
  stop_grace_period: 10s
  depends_on:
    plant: { condition: service_healthy }

x-follower-env: &follower-env
  <<: *six
  FLOTILLA_FLEET: ${FLOTILLA_FLEET:-demo}
  FLOTILLA_CONNECT: quic/plant:7447
  FLOTILLA_LISTEN: quic/0.0.0.0:7447
  FLOTILLA_PKI: /pki
  RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

x-health: &health
  interval: 3s
  timeout: 4s
  retries: 3
  start_period: 10s

services:
  # The PKI service issues f4-f6 too (an existing PKI is kept; only they are added) and
  # hands them their bundles.
  pki:
    environment: *six
    volumes:
      - pki-follower-f4:/pki/bundles/follower-f4
      - pki-follower-f5:/pki/bundles/follower-f5
      - pki-follower-f6:/pki/bundles/follower-f6
  plant: { environment: *six }
  leader: { environment: *six }
  follower-f1: { environment: *six }
  follower-f2: { environment: *six }
  follower-f3: { environment: *six }
  recorder: { environment: *six }

  follower-f4:
    <<: *follower
    hostname: follower-f4
    command: [flotilla-follower, --id, f4]
    environment: *follower-env
    volumes:
      - pki-follower-f4:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, follower/f4, -e, quic/127.0.0.1:7447]

  follower-f5:
    <<: *follower
    hostname: follower-f5
    command: [flotilla-follower, --id, f5]
    environment: *follower-env
    volumes:
      - pki-follower-f5:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, follower/f5, -e, quic/127.0.0.1:7447]

  follower-f6:
    <<: *follower
    hostname: follower-f6
    command: [flotilla-follower, --id, f6]
    environment: *follower-env
    volumes:
      - pki-follower-f6:/pki:ro
    healthcheck:
      <<: *health
      test: [CMD, flotilla, health, follower/f6, -e, quic/127.0.0.1:7447]

volumes:
  pki-follower-f4:
  pki-follower-f5:
  pki-follower-f6:
