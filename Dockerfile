# gaze in a container, for x86_64 and aarch64 (a Raspberry Pi 4/5, a Jetson):
#
#   docker buildx build --platform linux/amd64,linux/arm64 -t gaze .
#
# libtorch comes from scripts/install-libtorch.sh, the installer the README's set-up uses
# (PyPI wheels, hash-pinned), for the platform being built. NOT built or tested in this
# project's CI: its machines have no Docker engine.
FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-pip \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY scripts/install-libtorch.sh scripts/install-libtorch.sh
RUN GAZE_LIBTORCH_DIR=/opt/libtorch GAZE_WHEEL_CACHE=/tmp/wheels bash scripts/install-libtorch.sh \
 && rm -rf /tmp/wheels
ENV LIBTORCH=/opt/libtorch
COPY . .
RUN cargo build --release --locked

FROM debian:bookworm-slim
COPY --from=build /opt/libtorch/lib /opt/libtorch/lib
COPY --from=build /src/target/release/gaze /usr/local/bin/gaze
COPY --from=build /src/config /etc/gaze/config
COPY --from=build /src/web /usr/share/gaze/web
ENV LD_LIBRARY_PATH=/opt/libtorch/lib
WORKDIR /var/lib/gaze
RUN cp -r /etc/gaze/config ./config && mkdir -p models
EXPOSE 8080
CMD ["gaze", "serve", "--bind", "0.0.0.0:8080"]
