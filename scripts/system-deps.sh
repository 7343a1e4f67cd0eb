#!/usr/bin/env bash
# Debian packages vitrina needs beyond PyPI, installed only when missing.
#   usage: scripts/system-deps.sh runtime   # libusb (open3d-cpu's import needs it)
#          scripts/system-deps.sh test      # + what the browser tests need
set -eo pipefail
want=()
ldconfig -p | grep -q 'libusb-1.0.so.0' || want+=(libusb-1.0-0)
if [[ "${1:-runtime}" == test ]]; then
  # the viewer's browser tests (issue 7): Debian's chromium, driven by Playwright (never `playwright install`)
  [[ -x /usr/bin/chromium ]] || want+=(chromium)
  command -v npm >/dev/null || want+=(npm)  # `npm ci` of tests/viewer (the WebXR emulator iwer)
fi
((${#want[@]} == 0)) && exit 0
if [[ $(id -u) != 0 ]]; then SUDO=sudo; else SUDO=; fi
echo "installing Debian packages: ${want[*]}"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get install -y -q --no-install-recommends "${want[@]}" >/dev/null 2>&1 \
  || { $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q --no-install-recommends "${want[@]}" >/dev/null; }
