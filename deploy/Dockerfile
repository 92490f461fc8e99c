# One image with both binaries, for deploy/kubernetes:
#   docker build -f deploy/Dockerfile -t mergesweep:0.1.0 .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release -p coordinator -p worker

FROM debian:bookworm-slim
COPY --from=build /src/target/release/coordinator /src/target/release/worker /usr/local/bin/
ENTRYPOINT []
CMD ["coordinator", "--help"]
