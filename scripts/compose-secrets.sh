#!/bin/sh
# Makes compose.yaml's secrets next to it, where they are missing (random, 48 hex digits):
#
#   gaze_token                   the API's token (curl -H "Authorization: Bearer $(cat gaze_token)")
#   mqtt_gaze_password           the daemon's login at the broker
#   mqtt_homeassistant_password  Home Assistant's login at the broker (user homeassistant)
#
# Compose mounts a secret with the file's own owner and mode, and gaze runs as uid 10001:
# the daemon's two files belong to uid 10001 and to your group, mode 0440 (readable by the
# container and by you, by nobody else); that chown needs root, so the script asks sudo
# when you are not root. The broker's start runs as root and reads the third (0400, yours).
#
#   sh scripts/compose-secrets.sh [FOLDER]     (default: the folder of compose.yaml)
set -eu
cd "${1:-$(dirname "$0")/..}"
umask 077
for f in gaze_token mqtt_gaze_password mqtt_homeassistant_password; do
  if [ ! -s "$f" ]; then
    od -An -N24 -tx1 /dev/urandom | tr -d ' \n' >"$f"
    echo >>"$f"
    echo "compose-secrets: wrote $PWD/$f"
  fi
done
chmod 0400 mqtt_homeassistant_password
group=$(id -g)
if [ "$(id -u)" = 0 ]; then sudo=""; else sudo=sudo; fi
$sudo chown "10001:$group" gaze_token mqtt_gaze_password
$sudo chmod 0440 gaze_token mqtt_gaze_password
echo "compose-secrets: gaze_token and mqtt_gaze_password belong to uid 10001 (the container's user) and group $group, mode 0440"
