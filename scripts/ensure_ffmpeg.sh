#!/usr/bin/env bash
# Makes sure the system ffmpeg (and ffprobe) is installed: NemoSplat-rs decodes video with it
# (every codec, B-frame streams included). Installs Debian's package when missing.
set -euo pipefail
if command -v ffmpeg >/dev/null 2>&1 && command -v ffprobe >/dev/null 2>&1; then
  exit 0
fi
echo "== installing ffmpeg (Debian package)"
if [ "$(id -u)" -eq 0 ]; then
  SUDO=""
elif command -v sudo >/dev/null 2>&1; then
  SUDO="sudo"
else
  echo "error: ffmpeg is missing and cannot be installed without root; install the ffmpeg package" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq >/dev/null
$SUDO apt-get install -y -qq --no-install-recommends ffmpeg >/dev/null
command -v ffmpeg >/dev/null && command -v ffprobe >/dev/null
