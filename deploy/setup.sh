#!/usr/bin/env bash
# Idempotent set-up for a fresh machine: checks the Rust toolchain, installs libtorch (as the
# torch==2.13.0 wheel from PyPI, into a virtual environment outside the clone) once, and writes
# an env file that the other scripts source. A second run only checks and takes seconds.
#
# `setup.sh --zenohd` (what deploy/test.sh runs) also installs, once, the zenohd router that the
# router-layout test runs: `cargo install --locked zenohd@1.10.2`, the Zenoh of Cargo.lock, a
# compile of about 11 minutes on two cores. The quickstart does not need it.
#
# Overridable: BODYGUARD_CACHE (default ~/.cache/bodyguard), BODYGUARD_TORCH_VENV (default
# $BODYGUARD_CACHE/torch-2.13.0), BODYGUARD_TARGET_DIR (the CARGO_TARGET_DIR to write; default
# $BODYGUARD_CACHE/target/<clone>-<hash of the clone's path>), BODYGUARD_ZENOHD_ROOT (default
# $BODYGUARD_CACHE/zenohd-1.10.2); BODYGUARD_NO_ZENOHD=1 skips zenohd even with --zenohd (the
# router-layout test then says SKIPPED).
set -euo pipefail
cd "$(dirname "$0")/.."

WITH_ZENOHD=0
for arg in "$@"; do
  case $arg in
    --zenohd) WITH_ZENOHD=1 ;;
    *) printf 'setup: error: unknown argument %s (usage: setup.sh [--zenohd])\n' "$arg" >&2; exit 2 ;;
  esac
done

TORCH_VERSION=2.13.0
# The Zenoh the workspace links (Cargo.lock): the router of the cross-host tests speaks the same.
ZENOHD_VERSION=1.10.2
CACHE=${BODYGUARD_CACHE:-$HOME/.cache/bodyguard}
VENV=${BODYGUARD_TORCH_VENV:-$CACHE/torch-$TORCH_VERSION}
ZENOHD_ROOT=${BODYGUARD_ZENOHD_ROOT:-$CACHE/zenohd-$ZENOHD_VERSION}
ZENOHD=$ZENOHD_ROOT/bin/zenohd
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

# zenohd, for the router-layout test (tests/tests/distributed/router_layout.rs). A compile of
# 336 crates: 11 minutes on an idle 2-core machine, once; then this only checks its version.
# Once installed, the env file names it whether or not --zenohd was given.
zenohd_ok() { [ -x "$ZENOHD" ] && "$ZENOHD" --version 2>/dev/null | grep -q "v$ZENOHD_VERSION"; }
if zenohd_ok; then
  say "zenohd $ZENOHD_VERSION already in $ZENOHD_ROOT"
elif [ "$WITH_ZENOHD" = 0 ]; then
  :
elif [ "${BODYGUARD_NO_ZENOHD:-0}" != 0 ]; then
  say "BODYGUARD_NO_ZENOHD set: not installing zenohd (the router-layout test will say SKIPPED)"
else
  say "installing zenohd $ZENOHD_VERSION into $ZENOHD_ROOT (a compile of about 11 minutes on 2 cores, once)"
  # In cargo's own temporary directory, not in a clone's CARGO_TARGET_DIR (if one is exported).
  env -u CARGO_TARGET_DIR cargo install --quiet --locked "zenohd@$ZENOHD_VERSION" --root "$ZENOHD_ROOT" \
    || die "cargo install zenohd@$ZENOHD_VERSION failed (BODYGUARD_NO_ZENOHD=1 skips it)"
  zenohd_ok || die "zenohd $ZENOHD_VERSION did not install into $ZENOHD_ROOT"
fi

cat >"$ENV_FILE.tmp" <<ENV
# Written by deploy/setup.sh; sourced by deploy/*.sh. Safe to source by hand.
export LIBTORCH="$LIBTORCH"
export LD_LIBRARY_PATH="$LIBTORCH/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
export BODYGUARD_CACHE="$CACHE"
export CARGO_TARGET_DIR="\${BODYGUARD_TARGET_DIR:-$TARGET_OF_CLONE}"
$(zenohd_ok && printf 'export BODYGUARD_ZENOHD="%s"' "$ZENOHD")
ENV
mv "$ENV_FILE.tmp" "$ENV_FILE"
say "LIBTORCH=$LIBTORCH"
if zenohd_ok; then say "BODYGUARD_ZENOHD=$ZENOHD"; fi
# shellcheck source=/dev/null
source "$ENV_FILE"
say "CARGO_TARGET_DIR=$CARGO_TARGET_DIR (this clone's build cache)"
say "wrote $ENV_FILE (source it to build or run by hand)"
