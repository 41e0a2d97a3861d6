# gaze in a container, for x86_64 and aarch64 (a Raspberry Pi 4/5, a Jetson):
#
#   docker build -t gaze .
#   (umask 077 && openssl rand -hex 24 > gaze_token)   # the API's token: yours alone; keep it
#   docker run -d -p 8080:8080 -e GAZE_SERVER__TOKEN="$(cat gaze_token)" -v gaze:/var/lib/gaze gaze
#
# Both platforms at once (`docker buildx build --platform linux/amd64,linux/arm64 -t gaze .`)
# need a buildx builder with the docker-container driver and qemu-user binfmt handlers on an
# x86_64 host, and `--push` (or one platform with `--load`); the arm64 half compiles under
# emulation for hours (docs/guide/install.md; not tried here). On an arm64 board the plain
# `docker build` builds natively.
#
# libtorch comes from scripts/install-libtorch.sh, the installer the README's set-up uses
# (PyPI wheels, hash-pinned), for the platform being built. The runtime file set is
# scripts/runtime-root.sh's, which scripts/check-container.sh also builds and starts (with
# this file's ENV, USER and CMD) on machines without a Docker engine. The image itself is
# not built in this project's CI (no engine there); docs/guide/install.md ("What was
# checked, and how") says how it was built and run in a real engine by hand.
FROM rust:1.95-bookworm AS build
# python3-pip: the libtorch installer; libclang-dev: bindgen for the v4l feature (webcams).
# hadolint ignore=DL3008
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-pip libclang-dev \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY scripts/install-libtorch.sh scripts/install-libtorch.sh
RUN GAZE_LIBTORCH_DIR=/opt/libtorch GAZE_WHEEL_CACHE=/tmp/wheels bash scripts/install-libtorch.sh \
 && rm -rf /tmp/wheels
ENV LIBTORCH=/opt/libtorch
COPY . .
# The `dist` profile: release without debug info, stripped.
RUN cargo build --profile dist --locked --features v4l \
 && bash scripts/runtime-root.sh target/dist/gaze /opt/libtorch/lib /rootfs

FROM debian:bookworm-slim
COPY --from=build /rootfs/ /
# An unprivileged user; dialout (20) opens the arm's serial port, video (44) the webcam.
# USER below names the uid alone: Docker then gives the process the user's supplementary
# groups from /etc/group; `USER 10001:10001` (or `--user 10001:10001`) would drop them and
# --device /dev/ttyUSB0 (root:dialout 0660) would be refused.
RUN groupadd --system --gid 10001 gaze \
 && useradd --system --uid 10001 --gid 10001 --groups dialout,video --no-create-home \
      --home-dir /var/lib/gaze --shell /usr/sbin/nologin gaze \
 && chown 10001:10001 /var/lib/gaze
ENV LD_LIBRARY_PATH=/opt/libtorch/lib
ENV GAZE_CONFIG=/usr/share/gaze/config/default.toml
ENV GAZE_SIM__SCENES_DIR=/usr/share/gaze/config/scenes
ENV GAZE_MODEL__DIR=/var/lib/gaze/models
ENV GAZE_VLM__CLIP_DIR=/var/lib/gaze/models/clip-vit-base-patch32
ENV GAZE_SERVER__BIND=0.0.0.0:8080
# One Home Assistant device across re-creations: the default node id is the host name,
# which in a container is its id. (A changed node id clears the old node's documents.)
ENV GAZE_MQTT__NODE_ID=gaze
# Tells gaze it runs in this image: its hints name --group-add and the volume, not the host's
# groups and folders.
ENV GAZE_CONTAINER=1
WORKDIR /var/lib/gaze
USER 10001
VOLUME ["/var/lib/gaze"]
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=10s --start-period=30s --retries=3 CMD ["gaze", "healthcheck"]
# Needs GAZE_SERVER__TOKEN or GAZE_SERVER__TOKEN_FILE (a Docker secret): without either it
# stops at once with a message that names both.
CMD ["gaze", "serve"]
