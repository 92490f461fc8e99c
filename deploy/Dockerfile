# syntax=docker/dockerfile:1
# One image with both binaries, for deploy/kubernetes:
#   docker build -f deploy/Dockerfile -t registry.example.com/mergesweep:0.1.0 .
#   docker push registry.example.com/mergesweep:0.1.0
# (replace registry.example.com with your registry, here and in the
# manifests). Rust 1.95, as the workspace's rust-version says.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
# The cargo registry and target/ live in BuildKit caches, so a rebuild
# after a source change compiles only what changed, not every dependency.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p coordinator -p worker \
    && install -D -t /out target/release/coordinator target/release/worker

FROM debian:bookworm-slim
# ca-certificates: workers dialling an https:// coordinator without
# --tls-ca trust the system's roots.
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin mergesweep
COPY --from=build /out/coordinator /out/worker /usr/local/bin/
USER 10001
ENTRYPOINT []
CMD ["coordinator", "--help"]
