#!/usr/bin/env bash
# Idempotent set-up for a fresh machine: checks the Rust toolchain, installs libtorch (as the
# torch==2.13.0 wheel from PyPI, into a virtual environment outside the clone) once, and writes
# an env file that the other scripts source. A second run only checks and takes seconds.
#
# Overridable: BODYGUARD_CACHE (default ~/.cache/bodyguard), BODYGUARD_TORCH_VENV (default
# $BODYGUARD_CACHE/torch-2.13.0), BODYGUARD_TARGET_DIR (the CARGO_TARGET_DIR to write; default
# $BODYGUARD_CACHE/target/<clone>-<hash of the clone's path>).
set -euo pipefail
cd "$(dirname "$0")/.."

TORCH_VERSION=2.13.0
CACHE=${BODYGUARD_CACHE:-$HOME/.cache/bodyguard}
VENV=${BODYGUARD_TORCH_VENV:-$CACHE/torch-$TORCH_VERSION}
# One build cache per clone: cargo fingerprints a workspace's own sources by their path relative
# to the workspace, so two clones sharing a target directory would run each other's stale
# binaries (with the other clone's CARGO_MANIFEST_DIR compiled in). The env file derives the
# directory from the clone it is sourced in, so sourcing it by hand picks the right one too.
TARGET_OF_CLONE='$(r=$(git rev-parse --show-toplevel 2>/dev/null || pwd); printf "%s/target/%s-%s" "$BODYGUARD_CACHE" "$(basename "$r")" "$(printf "%s" "$r" | sha256sum | cut -c1-12)")'
ENV_FILE=$CACHE/env

say() { printf 'setup: %s\n' "$*"; }
die() { printf 'setup: error: %s\n' "$*" >&2; exit 1; }

command -v cargo >/dev/null 2>&1 || die "cargo not found; install Rust with rustup (https://rustup.rs)"
say "cargo: $(cargo --version)"
mkdir -p "$CACHE"

# The installed wheel's metadata says which torch it is, without the seconds an import takes.
torch_dir() {
  local d
  for d in "$VENV"/lib/python3*/site-packages; do
    if [ -d "$d/torch-$TORCH_VERSION.dist-info" ] && [ -f "$d/torch/lib/libtorch_cpu.so" ]; then
      echo "$d/torch"
      return 0
    fi
  done
  return 1
}

if torch_dir >/dev/null; then
  say "torch $TORCH_VERSION already in $VENV"
else
  PY=$(command -v python3.11 || command -v python3 || true)
  [ -n "$PY" ] || die "python3 not found; it is needed once, to fetch libtorch from PyPI"
  say "installing torch==$TORCH_VERSION into $VENV (about 90 s and 4.7 GB, once)"
  "$PY" -m venv "$VENV" || die "python3 -m venv failed (on Debian or Ubuntu: apt install python3-venv)"
  # The CPU wheel is the default on PyPI for this platform; it carries libtorch's shared libraries.
  "$VENV/bin/pip" install --quiet --disable-pip-version-check "torch==$TORCH_VERSION"
  torch_dir >/dev/null || die "torch $TORCH_VERSION did not install into $VENV"
fi

LIBTORCH=$(torch_dir)

cat >"$ENV_FILE.tmp" <<ENV
# Written by deploy/setup.sh; sourced by deploy/*.sh. Safe to source by hand.
export LIBTORCH="$LIBTORCH"
export LD_LIBRARY_PATH="$LIBTORCH/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
export BODYGUARD_CACHE="$CACHE"
export CARGO_TARGET_DIR="\${BODYGUARD_TARGET_DIR:-$TARGET_OF_CLONE}"
ENV
mv "$ENV_FILE.tmp" "$ENV_FILE"
say "LIBTORCH=$LIBTORCH"
# shellcheck source=/dev/null
source "$ENV_FILE"
say "CARGO_TARGET_DIR=$CARGO_TARGET_DIR (this clone's build cache)"
say "wrote $ENV_FILE (source it to build or run by hand)"
