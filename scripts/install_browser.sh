#!/usr/bin/env bash
# Headless Chromium for the browser tests (tests/test_viewer.py opens the `--export html` pages
# in it). Debian's `chromium` package, installed with apt-get when it is absent and this runs as
# root; best effort: without root, apt or a mirror it says why and exits 0, and those tests skip
# with a message.
#
#   bash scripts/install_browser.sh
set -uo pipefail
if command -v chromium >/dev/null 2>&1; then
  echo "install_browser: $(command -v chromium) is there" >&2
  exit 0
fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "install_browser: chromium absent and not installable here (needs root and apt-get); the browser tests will skip" >&2
  exit 0
fi
{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium; } \
  || echo "install_browser: could not install chromium; the browser tests will skip" >&2
exit 0
