#!/bin/sh
# Build the Toxiproxy server (github.com/Shopify/toxiproxy/v2, v2.11.0) into <repo>/tools/bin.
#
#   tools/install_toxiproxy.sh        # idempotent: does nothing if tools/bin/toxiproxy-server exists
#
# Needs Go (the `go` command) and access to the Go module proxy. The fault tests call this script
# (session fixture in tests/faults/conftest.py) and skip the link-fault tests, stating why, when the
# build fails. Exit code 0 when the binary is there afterwards, 1 otherwise.
set -eu
VERSION="v2.11.0"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
BIN_DIR="$ROOT/tools/bin"
TARGET="$BIN_DIR/toxiproxy-server"
STAMP="$BIN_DIR/.toxiproxy-$VERSION"
if [ -x "$TARGET" ] && [ -f "$STAMP" ]; then
    exit 0
fi
if ! command -v go >/dev/null 2>&1; then
    for candidate in /usr/local/go/bin/go /usr/lib/go/bin/go; do
        if [ -x "$candidate" ]; then PATH="$(dirname "$candidate"):$PATH"; export PATH; break; fi
    done
fi
if ! command -v go >/dev/null 2>&1; then
    echo "install_toxiproxy: no 'go' command on PATH" >&2
    exit 1
fi
mkdir -p "$BIN_DIR"
# A private module and build cache under tools/ keeps the build from touching the user's GOPATH.
GOBIN="$BIN_DIR" GOPATH="${GOPATH:-$ROOT/tools/.gopath}" GOFLAGS="${GOFLAGS:--modcacherw}" \
    go install "github.com/Shopify/toxiproxy/v2/cmd/server@$VERSION"
mv -f "$BIN_DIR/server" "$TARGET"
test -x "$TARGET"
touch "$STAMP"
