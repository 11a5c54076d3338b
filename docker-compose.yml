# CPML on a private network: a Zenoh router, the fusion server, 2 robot agents and one
# emulated link (netem) per robot on the path between that robot and the router. Every
# participant authenticates to the router and is limited to its role, and every Zenoh link
# runs on TLS with the deployment's own certificates (docs/security.md).
# Written by `cpml deploy init --robots 1,2` (the repository's docker-compose.yml is the file
# for robots 1 and 2); works with docker-compose 1.29 (Compose Specification, no `version:`).
#
#   docker/build-local.sh                                   # images without a registry
#   cargo run --release -p cpml -- deploy init --out deploy/secrets   # [--robots 1..N]
#   docker-compose -f FILE --env-file deploy/secrets/credentials.env up -d
#   cpml query --connect tls/127.0.0.1:7447 --tls-ca deploy/secrets/ca/ca.pem --mode client \
#        --zenoh-user operator \
#        --zenoh-password "$(grep OPERATOR deploy/secrets/credentials.env | cut -d= -f2)"
#   docker-compose -f FILE --env-file deploy/secrets/credentials.env down -v
# FILE: this file (the repository's docker-compose.yml is compose's default; deploy init writes
# deploy/secrets/docker-compose.yml for its robots).
#
# Every service restarts unless stopped; the server keeps its map in the `server-state`
# volume across restarts (`down -v` removes it). credentials.env also carries
# CPML_SECRETS_DIR (where deploy init wrote) and CPML_ROUTER_PORT, so later commands need
# nothing else.
#
# Settings (environment or the --env-file): CPML_LINK_PROFILE_<robot> (ideal; any shipped
# profile: 6g-hrllc, 5g-urllc, 5g-embb, wifi6, wifi6-congested, lte), CPML_LAYOUT (layout1),
# CPML_SCENARIO (horizontal-diagonal), CPML_SEED (1), CPML_ROUTER_PORT (7447, on 127.0.0.1),
# CPML_SECRETS_DIR (./deploy/secrets), CPML_IMAGE_TAG (local), RUST_LOG (info).
# docs/containers.md has the details.

x-health: &health
  interval: 2s
  timeout: 5s
  retries: 60

services:
  router:
    image: cpml/router:${CPML_IMAGE_TAG:-local}
    restart: unless-stopped
    command: ["--zenoh-config", "/etc/cpml/router.json5"]
    volumes:
      - ${CPML_SECRETS_DIR:-./deploy/secrets}:/etc/cpml:ro
    ports:
      - "127.0.0.1:${CPML_ROUTER_PORT:-7447}:7447"
    environment:
      # refused logins are logged (Zenoh reports them at debug)
      RUST_LOG: ${RUST_LOG:-info,zenoh_transport::unicast::establishment::accept=debug}
      # the health check connects as the operator, over TLS
      CPML_TLS_CA: /etc/cpml/ca/ca.pem
      CPML_ZENOH_USER: operator
      CPML_ZENOH_PASSWORD: ${CPML_PASSWORD_OPERATOR:?run cpml deploy init and pass --env-file}
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/127.0.0.1:7447", "--no-multicast-scouting"]
    networks: [cpml]

  server:
    image: cpml/fusion-server:${CPML_IMAGE_TAG:-local}
    restart: unless-stopped
    command: ["--mode", "client", "--connect", "tls/router:7447", "--no-multicast-scouting"]
    environment:
      RUST_LOG: ${RUST_LOG:-info}
      CPML_TLS_CA: /etc/cpml-ca/ca.pem
      CPML_LAYOUT: ${CPML_LAYOUT:-layout1}
      CPML_ROBOT_IDS: "1,2"
      CPML_ZENOH_USER: server
      CPML_ZENOH_PASSWORD: ${CPML_PASSWORD_SERVER:?run cpml deploy init and pass --env-file}
      # the map survives a crash or an upgrade: restored at start, written every 5 s
      CPML_MAP_SNAPSHOT: /var/lib/cpml/map.snapshot
    volumes:
      - server-state:/var/lib/cpml
      - ${CPML_SECRETS_DIR:-./deploy/secrets}/ca:/etc/cpml-ca:ro
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/router:7447", "--no-multicast-scouting", "--query", "cpml/server/stats"]
    networks: [cpml]

  netem1:
    image: cpml/netem:${CPML_IMAGE_TAG:-local}
    restart: unless-stopped
    environment: &netem
      RUST_LOG: ${RUST_LOG:-info}
      CPML_NETEM_LINK: robot1
      CPML_NETEM_TRANSPORT: tcp
      CPML_NETEM_LISTEN_ADDR: 0.0.0.0:7447
      CPML_NETEM_UPSTREAM: router:7447
      CPML_NETEM_PROFILE: ${CPML_LINK_PROFILE_1:-ideal}
      CPML_NETEM_SEED: "1"
      CPML_MODE: client
      CPML_CONNECT: tls/router:7447
      CPML_TLS_CA: /etc/cpml-ca/ca.pem
      CPML_NO_MULTICAST_SCOUTING: "true"
      CPML_ZENOH_USER: netem
      CPML_ZENOH_PASSWORD: ${CPML_PASSWORD_NETEM:?run cpml deploy init and pass --env-file}
    volumes:
      - ${CPML_SECRETS_DIR:-./deploy/secrets}/ca:/etc/cpml-ca:ro
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--query", "cpml/netem/robot1/stats"]
    networks: [cpml]

  netem2:
    image: cpml/netem:${CPML_IMAGE_TAG:-local}
    restart: unless-stopped
    environment:
      <<: *netem
      CPML_NETEM_LINK: robot2
      CPML_NETEM_PROFILE: ${CPML_LINK_PROFILE_2:-ideal}
      CPML_NETEM_SEED: "2"
    volumes:
      - ${CPML_SECRETS_DIR:-./deploy/secrets}/ca:/etc/cpml-ca:ro
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--query", "cpml/netem/robot2/stats"]
    networks: [cpml]

  agent1:
    image: cpml/robot-agent:${CPML_IMAGE_TAG:-local}
    restart: unless-stopped
    # through its link: a client, so its traffic cannot go around the link
    command: ["--id", "1", "--mode", "client", "--connect", "tls/netem1:7447", "--no-multicast-scouting", "--clock-offset-ms", "300", "--clock-drift-ppm", "50"]
    environment: &agent
      RUST_LOG: ${RUST_LOG:-info}
      CPML_LAYOUT: ${CPML_LAYOUT:-layout1}
      CPML_SCENARIO: ${CPML_SCENARIO:-horizontal-diagonal}
      CPML_SEED: ${CPML_SEED:-1}
      CPML_TLS_CA: /etc/cpml-ca/ca.pem
      CPML_ZENOH_USER: robot1
      CPML_ZENOH_PASSWORD: ${CPML_PASSWORD_ROBOT1:?run cpml deploy init and pass --env-file}
    volumes:
      - ${CPML_SECRETS_DIR:-./deploy/secrets}/ca:/etc/cpml-ca:ro
    depends_on:
      server:
        condition: service_healthy
      netem1:
        condition: service_healthy
    healthcheck:
      <<: *health
      # straight to the router (not through the link): is this robot's token there?
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/router:7447", "--no-multicast-scouting", "--alive", "cpml/alive/robot/1"]
    networks: [cpml]

  agent2:
    image: cpml/robot-agent:${CPML_IMAGE_TAG:-local}
    restart: unless-stopped
    command: ["--id", "2", "--mode", "client", "--connect", "tls/netem2:7447", "--no-multicast-scouting", "--clock-offset-ms", "-200", "--clock-drift-ppm", "-30"]
    environment:
      <<: *agent
      CPML_ZENOH_USER: robot2
      CPML_ZENOH_PASSWORD: ${CPML_PASSWORD_ROBOT2:?run cpml deploy init and pass --env-file}
    volumes:
      - ${CPML_SECRETS_DIR:-./deploy/secrets}/ca:/etc/cpml-ca:ro
    depends_on:
      server:
        condition: service_healthy
      netem2:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/router:7447", "--no-multicast-scouting", "--alive", "cpml/alive/robot/2"]
    networks: [cpml]

volumes:
  server-state: {}

networks:
  cpml:
    driver: bridge
