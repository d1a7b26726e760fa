#!/usr/bin/env bash
# The lint-only tools `make lint` runs, pinned and built once into a cache outside the
# repository (about 6 minutes on 2 cores the first time, nothing after). Not part of
# `scripts/setup.sh`: a newcomer running `make run` or `make test` never waits for them.
# Prints the folder to put on PATH.
set -euo pipefail

MACHETE_VERSION=0.9.2
DENY_VERSION=0.20.2
CACHE="${RCI_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/rci}"
TOOLS="$CACHE/tools"

say() { printf '[lint-tools] %s\n' "$*" >&2; }

have() { # tool version
    [ -x "$TOOLS/bin/$1" ] && "$TOOLS/bin/$1" --version 2>/dev/null | grep -q "$2"
}

if ! have cargo-machete "$MACHETE_VERSION"; then
    say "installing cargo-machete $MACHETE_VERSION into $TOOLS, once"
    cargo install --quiet --locked --root "$TOOLS" --version "$MACHETE_VERSION" cargo-machete
fi
if ! have cargo-deny "$DENY_VERSION"; then
    say "installing cargo-deny $DENY_VERSION into $TOOLS, once"
    cargo install --quiet --locked --root "$TOOLS" --version "$DENY_VERSION" cargo-deny
fi
echo "$TOOLS/bin"
