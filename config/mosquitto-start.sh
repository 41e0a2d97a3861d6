#!/bin/sh
# compose.yaml's broker: writes Mosquitto's password file from the secrets at every start
# (a changed secret takes effect at the next `docker compose up -d`), then runs the broker
# with config/mosquitto.conf, which admits no anonymous client.
#
#   MOSQUITTO_DIR (default /mosquitto) and SECRETS_DIR (default /run/secrets) move it, for
#   the test that runs it outside a container (tests/integrations/compose_broker.rs).
set -eu
dir=${MOSQUITTO_DIR:-/mosquitto}
secrets=${SECRETS_DIR:-/run/secrets}
pw=$dir/data/passwd
umask 077
mkdir -p "$dir/data"
rm -f "$pw.new"
for user in gaze homeassistant; do
  secret=$secrets/mqtt_${user}_password
  if [ ! -s "$secret" ]; then
    echo "mosquitto: the secret $secret is missing or empty: run scripts/compose-secrets.sh next to compose.yaml" >&2
    exit 1
  fi
  p=$(head -n 1 "$secret")
  # The password on stdin, not on the command line.
  if [ -e "$pw.new" ]; then
    printf '%s\n%s\n' "$p" "$p" | mosquitto_passwd "$pw.new" "$user" >/dev/null
  else
    printf '%s\n%s\n' "$p" "$p" | mosquitto_passwd -c "$pw.new" "$user" >/dev/null
  fi
done
# The image's broker drops to the user `mosquitto`, which must read the file.
if id mosquitto >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  chown mosquitto:mosquitto "$pw.new" "$dir/data"
fi
mv "$pw.new" "$pw"
exec mosquitto -c "$dir/config/mosquitto.conf"
