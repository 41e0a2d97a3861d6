# gaze with the Mosquitto broker for Home Assistant:  docker compose up -d
# The token: put a long random secret in ./gaze_token (e.g. `openssl rand -hex 24 > gaze_token`).
services:
  gaze:
    build: .
    image: gaze
    restart: unless-stopped
    ports:
      - "8080:8080"
    environment:
      GAZE_SERVER__TOKEN_FILE: /run/secrets/gaze_token
      # The home-automation integration (docs/home-assistant.md), through the broker below.
      GAZE_MQTT__URL: mqtt://mosquitto:1883
      # A real arm and webcam instead of the simulator (docs/guide/install.md, "In a
      # container"; edit a copy of config/mycobot.toml and mount it for other ports):
      # GAZE_CONFIG: /usr/share/gaze/config/mycobot.toml
    secrets:
      - gaze_token
    volumes:
      - gaze:/var/lib/gaze
    # devices:
    #   - /dev/ttyUSB0:/dev/ttyUSB0   # the arm (or /dev/ttyACM0)
    #   - /dev/video0:/dev/video0     # the webcam
    # group_add:                      # when the host's dialout/video gids differ from 20/44
    #   - "20"
    #   - "44"
    depends_on:
      - mosquitto
  mosquitto:
    image: eclipse-mosquitto:2
    restart: unless-stopped
    ports:
      - "1883:1883"
    volumes:
      - ./config/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
      - mosquitto:/mosquitto/data
secrets:
  gaze_token:
    file: ./gaze_token
volumes:
  gaze:
  mosquitto:
