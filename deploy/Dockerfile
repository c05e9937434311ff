# neuropilot serve in a container: a release build, then a small runtime image with a non-root
# user. Build from the repository's root:
#   docker build -f deploy/Dockerfile -t neuropilot:latest .
# The config and the weights directory are mounted (deploy/kubernetes/neuropilot.yaml does it);
# without mounts the image serves with the defaults and an empty weights directory.

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY src src
COPY benches benches
COPY assets assets
RUN cargo build --release --locked --bin neuropilot

FROM debian:bookworm-slim
# the service's user: no login, no home beyond its data; iceoryx2 keeps its files in /tmp
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/neuropilot --shell /usr/sbin/nologin neuropilot \
    && mkdir -p /var/lib/neuropilot/weights /etc/neuropilot \
    && chown -R 10001:10001 /var/lib/neuropilot
COPY --from=build /src/target/release/neuropilot /usr/local/bin/neuropilot
COPY deploy/serve.toml /etc/neuropilot/serve.toml
USER 10001:10001
EXPOSE 50051
ENTRYPOINT ["/usr/local/bin/neuropilot"]
CMD ["serve", "--listen", "0.0.0.0:50051", "--config", "/etc/neuropilot/serve.toml", "--weights", "/var/lib/neuropilot/weights"]
