# Images for machines with a registry: a standard multi-stage build from the official Rust and
# Debian images. From the repository root:
#   docker build -f docker/Dockerfile --target fusion-server -t cpml/fusion-server:local .
# (targets: router, fusion-server, robot-agent, netem). Without a registry use
# docker/build-local.sh, which builds the same images from binaries built on the host.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p cpml -p fusion-server -p robot-agent -p netem-node --bins

FROM debian:bookworm-slim AS base
COPY --from=build /src/target/release/cpml /src/target/release/fusion-server \
     /src/target/release/robot-agent /src/target/release/netem /usr/local/bin/
WORKDIR /data

FROM base AS router
EXPOSE 7447
ENTRYPOINT ["/usr/local/bin/cpml", "router"]

FROM base AS fusion-server
ENTRYPOINT ["/usr/local/bin/fusion-server"]

FROM base AS robot-agent
ENTRYPOINT ["/usr/local/bin/robot-agent"]

FROM base AS netem
ENTRYPOINT ["/usr/local/bin/netem"]
