# gaze in a container. NOT built or tested in this project's CI (its machines have no
# Docker engine); it takes the official libtorch CPU archive instead of the PyPI wheels.
FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends unzip curl && rm -rf /var/lib/apt/lists/*
RUN curl -fsSL -o /tmp/libtorch.zip \
      "https://download.pytorch.org/libtorch/cpu/libtorch-shared-with-deps-2.13.0%2Bcpu.zip" \
 && unzip -q /tmp/libtorch.zip -d /opt && rm /tmp/libtorch.zip
ENV LIBTORCH=/opt/libtorch LD_LIBRARY_PATH=/opt/libtorch/lib
WORKDIR /src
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
