# gaze with the Mosquitto broker for Home Assistant. First make the secrets (the API's token
# and the broker's two passwords; docs/guide/install.md, "With compose"), then start:
#
#   sh scripts/compose-secrets.sh && docker compose up -d
#
# The page and the API: http://<this host>:8080 (by name, IP address or localhost), with the
# token in gaze_token: every request, reads included, carries it.
services:
  gaze:
    build: .
    image: gaze
    restart: unless-stopped
    ports:
      - "8080:8080"
    environment:
      GAZE_SERVER__TOKEN_FILE: /run/secrets/gaze_token
      # The home-automation integration (docs/home-assistant.md), through the broker below,
      # logged in: the MQTT topics drive the arm as the API does.
      GAZE_MQTT__URL: mqtt://mosquitto:1883
      GAZE_MQTT__USERNAME: gaze
      GAZE_MQTT__PASSWORD_FILE: /run/secrets/mqtt_gaze_password
      # One Home Assistant device across updates: the default node id would be the host
      # name, which in a container is its id and changes at every re-creation. (The image
      # sets the same default; a changed node id clears the old one's documents.)
      GAZE_MQTT__NODE_ID: gaze
      # A real arm and webcam instead of the simulator (docs/guide/install.md, "In a
      # container"; edit a copy of config/mycobot.toml and mount it for other ports):
      # GAZE_CONFIG: /usr/share/gaze/config/mycobot.toml
    secrets:
      - gaze_token
      - mqtt_gaze_password
    volumes:
      - gaze:/var/lib/gaze
    # The image's user (uid 10001) is in the groups dialout (20) and video (44), which open
    # the devices when the host gives them those groups (Debian, Ubuntu, Raspberry Pi OS).
    # devices:
    #   - /dev/ttyUSB0:/dev/ttyUSB0   # the arm (or /dev/ttyACM0)
    #   - /dev/video0:/dev/video0     # the webcam
    # group_add:                      # only where the host's gids differ: `stat -c %g /dev/ttyUSB0`
    #   - "986"
    # Do not set `user: 10001:10001`: a user:group drops the image's dialout and video groups.
    depends_on:
      - mosquitto
  mosquitto:
    image: eclipse-mosquitto:2
    restart: unless-stopped
    # Writes the password file from the secrets, then runs Mosquitto with no anonymous
    # clients (config/mosquitto.conf).
    entrypoint: ["sh", "/mosquitto/config/start.sh"]
    ports:
      # The Docker host only: Home Assistant on this host (host networking) reaches
      # 127.0.0.1:1883; gaze reaches it on the compose network. For Home Assistant on another
      # machine write "1883:1883" (still with the passwords; docs/home-assistant.md).
      - "127.0.0.1:1883:1883"
    secrets:
      - mqtt_gaze_password
      - mqtt_homeassistant_password
    volumes:
      - ./config/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
      - ./config/mosquitto-start.sh:/mosquitto/config/start.sh:ro
      - mosquitto:/mosquitto/data
secrets:
  gaze_token:
    file: ./gaze_token
  mqtt_gaze_password:
    file: ./mqtt_gaze_password
  mqtt_homeassistant_password:
    file: ./mqtt_homeassistant_password
volumes:
  gaze:
  mosquitto:
