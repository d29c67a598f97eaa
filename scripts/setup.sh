#!/usr/bin/env bash
# Set up everything Scan Station needs on a Debian/Ubuntu machine. Idempotent.
#   scripts/setup.sh [--test] [--latest]
# System packages via apt when run as root; otherwise say exactly which to install.
# Then a virtualenv in .venv with the package and all its extras, and the web
# viewer's npm packages.
#
# Python packages are installed at the versions in scripts/constraints.txt, the
# set CI last passed with, so a green run stays green whatever the package index
# serves that day. --latest instead installs the newest versions pyproject.toml
# allows, into .venv-latest (the locked .venv is left alone): that is how the
# next break is found by us, not by a user. Refresh the lock on purpose, in a
# commit of its own, with scripts/lock.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
want_test=0
want_latest=0
for arg in "$@"; do
  case "$arg" in
    --test) want_test=1 ;;
    --latest) want_latest=1 ;;
    *) printf 'setup: unknown option %s (use --test, --latest)\n' "$arg" >&2; exit 2 ;;
  esac
done

log() { printf 'setup: %s\n' "$*" >&2; }

# -- system packages -----------------------------------------------------------
pkgs=(libusb-1.0-0 libgl1 libegl1 libgomp1 libglib2.0-0 python3-venv ca-certificates)
command -v node >/dev/null 2>&1 || pkgs+=(nodejs)
command -v npm >/dev/null 2>&1 || pkgs+=(npm)
if [ "$want_test" = 1 ]; then
  pkgs+=(chromium)
  # The programs the interop tests open our files in (tests/test_interop_*.py).
  pkgs+=(xvfb xauth cloudcompare prusa-slicer admesh)
  # systemd-analyze verify/security on the rendered unit (tests/test_hardening_systemd.py).
  pkgs+=(systemd)
  # A throwaway PostgreSQL server for the shop history tests (tests/pg.py runs initdb/pg_ctl).
  pkgs+=(postgresql)
fi
missing=()
for p in "${pkgs[@]}"; do
  # libglib2.0-0 is called libglib2.0-0t64 on newer releases: either will do.
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed"; then
    if [ "$p" = libglib2.0-0 ] && dpkg-query -W -f='${Status}' libglib2.0-0t64 2>/dev/null | grep -q "ok installed"; then
      continue
    fi
    if [ "$p" = chromium ] && command -v chromium >/dev/null 2>&1; then continue; fi
    missing+=("$p")
  fi
done
if [ "${#missing[@]}" -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    log "installing system packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2
    # Ubuntu names some packages differently; install what exists, one by one on failure.
    if ! apt-get install -y -qq --no-install-recommends "${missing[@]}" >&2; then
      for p in "${missing[@]}"; do
        apt-get install -y -qq --no-install-recommends "$p" >&2 || \
          { [ "$p" = libglib2.0-0 ] && apt-get install -y -qq libglib2.0-0t64 >&2; } || \
          log "warning: could not install $p"
      done
    fi
  else
    log "missing system packages: ${missing[*]}"
    log "install them with: sudo apt-get install ${missing[*]}"
    exit 1
  fi
fi

# -- python ---------------------------------------------------------------------
py="${PYTHON:-python3}"
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  log "Python 3.11 or newer is needed; $("$py" --version 2>&1) found"
  exit 1
fi
venv=.venv
[ "$want_latest" = 1 ] && venv=.venv-latest
if [ ! -x "$venv/bin/python" ]; then
  log "creating virtualenv $venv"
  "$py" -m venv "$venv"
fi
stamp="$venv/.scan-station-installed"
if [ "$want_latest" = 1 ]; then
  # Always re-resolved: the point is whatever the index serves today.
  log "installing the newest allowed versions into $venv"
  "$venv/bin/python" -m pip install -q --upgrade pip setuptools wheel >&2
  "$venv/bin/python" -m pip install -q --upgrade --upgrade-strategy eager -e ".[all]" >&2
  "$venv/bin/python" -m pip freeze --all --exclude-editable > "$venv/versions.txt"
  log "installed (differences from scripts/constraints.txt):"
  diff <(grep -v '^#' scripts/constraints.txt | sort) <(sort "$venv/versions.txt") >&2 || true
else
  sig="$(cat pyproject.toml scripts/constraints.txt | sha256sum | cut -d' ' -f1)"
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$sig" ] || ! "$venv/bin/python" -c 'import station, core' 2>/dev/null; then
    log "installing scan-station and its dependencies into $venv (versions from scripts/constraints.txt)"
    "$venv/bin/python" -m pip install -q -c scripts/constraints.txt pip setuptools wheel >&2
    "$venv/bin/python" -m pip install -q -c scripts/constraints.txt -e ".[all]" >&2
    echo "$sig" > "$stamp"
  fi
fi

# -- web viewer (three.js from the npm registry) ----------------------------------
if [ -f station/web/package.json ]; then
  wsig="$(cat station/web/package.json station/web/package-lock.json 2>/dev/null | sha256sum | cut -d' ' -f1)"
  wstamp="station/web/node_modules/.scan-station-installed"
  if [ ! -f "$wstamp" ] || [ "$(cat "$wstamp")" != "$wsig" ]; then
    log "installing web viewer packages (npm)"
    (cd station/web && { npm ci --no-audit --no-fund --silent || npm install --no-audit --no-fund --silent; }) >&2
    echo "$wsig" > "$wstamp"
  fi
fi
log "ready"
