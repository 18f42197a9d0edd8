#!/usr/bin/env bash
# Install Debian's chromium, which the HTML report's headless-browser test renders the page in,
# where apt can (as root). Without it that one test skips, saying why.
set -euo pipefail
command -v chromium >/dev/null && exit 0
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    echo "Chromium is not installed and cannot be here (needs root and apt-get): the report's" \
         "browser test will skip; install it with: apt-get install chromium" >&2
    exit 1
fi
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
