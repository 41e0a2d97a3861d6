#!/usr/bin/env bash
# Downloads openai/clip-vit-base-patch32 (Hugging Face layout) into
# models/clip-vit-base-patch32/, where `Clip::load` and config/mycobot.toml read it, for
# machines with internet access. gaze never downloads weights at build, test or run time.
#
# The work is `gaze clip fetch` (src/vlm/clip/fetch.rs): config.json, then model.safetensors
# or, where the hub's revision has none (it answers 404 EntryNotFound), pytorch_model.bin
# converted once to model.safetensors by gaze itself (no Python); tokenizer.json and
# preprocessor_config.json where present. Every file is checked against the size and hash
# (ETag) the hub declares, the tensors' names and shapes against ViT-B/32's, and the whole
# folder must load, before it is installed in one rename; a failure leaves nothing
# half-installed and an earlier install as it was.
#
# Hashes and revision, honestly: this script was written on a machine that cannot reach the
# hub, so no commit or sha256 is pinned here (none was invented). The first successful run
# records the commit it got and every file's sha256 in scripts/clip-vit-base-patch32.lock.json:
# commit that file, and from then on every fetch asks for exactly that commit and refuses
# files whose sha256 differs.
#
# Usage: scripts/fetch-clip.sh [--force] [other `gaze clip fetch` options]
# Environment:
#   GAZE_CLIP_ENDPOINT  the hub's base URL (default https://huggingface.co): a mirror, or a
#                       local copy of the hub's protocol (as tests/model/clip_fetch.rs uses)
#   GAZE_CLIP_REVISION  branch, tag or commit id (default: the lock's commit, else main)
#   GAZE_CLIP_REPO      another repository (default openai/clip-vit-base-patch32; others are
#                       checked against their own config.json)
#   GAZE_MODELS_DIR     where model folders go (default <repo>/models)
#   GAZE_CLIP_LOCK      the lock file (default scripts/<model>.lock.json)
#   GAZE_BIN            the gaze binary to run (default: build this checkout's, release)
set -euo pipefail

repo_root=$(cd "$(dirname "$0")/.." && pwd)
repo=${GAZE_CLIP_REPO:-openai/clip-vit-base-patch32}
name=${repo##*/}
dest=${GAZE_MODELS_DIR:-$repo_root/models}/$name
lock=${GAZE_CLIP_LOCK:-$repo_root/scripts/$name.lock.json}

if [[ -n ${GAZE_BIN:-} ]]; then
  gaze=$GAZE_BIN
elif command -v cargo >/dev/null; then
  echo "building gaze (cargo build --release) ..." >&2
  (cd "$repo_root" && cargo build --release --quiet)
  gaze=$repo_root/target/release/gaze
elif command -v gaze >/dev/null; then
  gaze=gaze
else
  echo "error: no gaze binary: install Rust (see docs/guide/install.md) or set GAZE_BIN" >&2
  exit 1
fi

exec "$gaze" clip fetch --repo "$repo" --dest "$dest" --lock "$lock" "$@"
