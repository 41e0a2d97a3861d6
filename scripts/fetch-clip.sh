#!/usr/bin/env bash
# Downloads openai/clip-vit-base-patch32 (Hugging Face layout: model.safetensors,
# config.json, tokenizer.json, preprocessor_config.json) into models/clip-vit-base-patch32/,
# for machines with internet access. gaze never downloads weights at build, test or run time;
# `Clip::load("models/clip-vit-base-patch32")` reads what this script leaves there.
#
# Hashes, honestly: this script was written on a machine that cannot reach the hub, so no
# sha256 is pinned for these files here (none was invented). Instead:
#   1. each large file is checked against the sha256 the hub itself declares for it (the
#      X-Linked-Etag header of a Git LFS file), which catches truncated or corrupt downloads;
#   2. the first download records every file's sha256 in scripts/clip-vit-base-patch32.sha256
#      and prints them: commit that file, and from then on every download is verified
#      against it (a changed file on the hub, or a tampered one, then fails loudly).
# Set GAZE_CLIP_REVISION to a commit id of the hub repository to pin the revision as well.
#
# Usage: scripts/fetch-clip.sh [--force]
# Environment: GAZE_CLIP_REVISION (default: main), GAZE_MODELS_DIR (default: <repo>/models).
set -euo pipefail

repo_root=$(cd "$(dirname "$0")/.." && pwd)
model=openai/clip-vit-base-patch32
revision=${GAZE_CLIP_REVISION:-main}
dest=${GAZE_MODELS_DIR:-$repo_root/models}/clip-vit-base-patch32
pins=$repo_root/scripts/clip-vit-base-patch32.sha256
base=https://huggingface.co/$model/resolve/$revision
files=(config.json preprocessor_config.json tokenizer.json model.safetensors)
force=${1:-}

command -v curl >/dev/null || { echo "error: curl is needed" >&2; exit 1; }
command -v sha256sum >/dev/null || { echo "error: sha256sum is needed" >&2; exit 1; }

mkdir -p "$dest"
tmp=$(mktemp -d "$dest/.fetch.XXXXXX")
trap 'rm -rf "$tmp"' EXIT

for f in "${files[@]}"; do
  if [[ -f "$dest/$f" && "$force" != "--force" ]]; then
    cp "$dest/$f" "$tmp/$f"
    echo "have $f"
    continue
  fi
  echo "downloading $model/$f ($revision) ..."
  curl -fL --retry 3 --progress-bar -o "$tmp/$f" "$base/$f"
  # For Git LFS files the hub names their sha256 in X-Linked-Etag.
  declared=$(curl -fsIL "$base/$f" | tr -d '\r' | awk 'tolower($1) == "x-linked-etag:" { gsub(/"/, "", $2); print $2 }' | tail -1)
  if [[ "$declared" =~ ^[0-9a-f]{64}$ ]]; then
    actual=$(sha256sum "$tmp/$f" | cut -d' ' -f1)
    if [[ "$actual" != "$declared" ]]; then
      echo "error: $f has sha256 $actual, but the hub declares $declared; not installing it" >&2
      exit 1
    fi
  fi
done

(cd "$tmp" && sha256sum "${files[@]}") > "$tmp/SHA256SUMS"
if [[ -f "$pins" ]]; then
  if ! (cd "$tmp" && sha256sum --quiet -c "$pins"); then
    echo "error: the files differ from the hashes pinned in $pins; not installing them" >&2
    echo "(if the hub's model changed on purpose, delete $pins and run again to record new ones)" >&2
    exit 1
  fi
  echo "all files match the hashes pinned in $pins"
else
  cp "$tmp/SHA256SUMS" "$pins"
  echo "no hashes were pinned yet; recorded these in $pins (commit that file):"
  cat "$pins"
fi

for f in "${files[@]}" SHA256SUMS; do
  mv -f "$tmp/$f" "$dest/$f"
done
echo "openai/clip-vit-base-patch32 is in $dest"
