#!/usr/bin/env bash
# Makes sure the viewer's browser test can run: Debian's Chromium (installed when missing) and
# playwright-core, pinned by crates/view/browser-test/package-lock.json (npm ci; it drives the
# system Chromium and downloads no browser of its own).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null 2>&1; then
  echo "== installing chromium (Debian package)"
  if [ "$(id -u)" -eq 0 ]; then SUDO=""; elif command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
    echo "error: chromium is missing and cannot be installed without root; install the chromium package" >&2
    exit 1
  fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq >/dev/null
  $SUDO apt-get install -y -qq --no-install-recommends chromium >/dev/null
fi
if ! command -v node >/dev/null 2>&1; then
  echo "error: node is missing (the viewer's browser test runs playwright-core on Node.js)" >&2
  exit 1
fi
if [ ! -d crates/view/browser-test/node_modules/playwright-core ]; then
  (cd crates/view/browser-test && npm ci --no-audit --no-fund --loglevel=error >/dev/null)
fi
