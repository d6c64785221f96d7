#!/bin/sh
# Install Debian's headless Chromium and its WebDriver (packages `chromium` and `chromium-driver`)
# for the console's browser test (tests/integration/test_console_live.py).
#
#   tools/install_chromium.sh     # idempotent: does nothing when both are on PATH
#
# `make test` runs it before pytest and goes on if it fails: the browser test then skips and says
# why. Needs root (CI and the developers' machines run as root) and Debian's package archive.
# Exit code 0 when both commands are there afterwards, 1 otherwise.
set -u
have() { command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; }
if have; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install_chromium: no apt-get here (not Debian?): the browser test will skip" >&2
    exit 1
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo -n"; else
        echo "install_chromium: not root and no sudo: the browser test will skip" >&2
        exit 1
    fi
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq >/dev/null 2>&1 || echo "install_chromium: apt-get update failed" >&2
$SUDO apt-get install -y -qq --no-install-recommends chromium chromium-driver >/dev/null 2>&1 \
    || echo "install_chromium: apt-get install chromium chromium-driver failed" >&2
if have; then
    exit 0
fi
echo "install_chromium: chromium or chromedriver still missing: the browser test will skip" >&2
exit 1
