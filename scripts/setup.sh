#!/usr/bin/env bash
# `make setup`: everything from nothing, idempotent. Debian packages (when root), the venv with
# pinned packages, this project in editable mode, and the offline ImageNet backbone weights.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=.venv

# 1. Debian packages: chromium for the browser tests, iproute2 for the network-namespace tests.
need_apt=()
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
command -v ip >/dev/null 2>&1 || need_apt+=(iproute2)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: apt-get install ${need_apt[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
  else
    echo "setup: warning: missing ${need_apt[*]} (not root or no apt-get); browser/namespace tests will skip" >&2
  fi
fi

# 2. The virtual environment with the pinned packages (re-installed only when a pin changes).
if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
# A registry download can arrive damaged (CI once failed on a playwright wheel whose sha256 did not
# match the index's; the same file downloaded fine a day later). pip then stops the whole install, so
# retry a few times, the later tries without pip's cache so a bad cached copy is not reused.
pip_install() {
  local attempt extra=()
  for attempt in 1 2 3; do
    if "$VENV/bin/pip" install -q --disable-pip-version-check "${extra[@]}" "$@" \
        2> >(grep -v "is ignored: it is neither" >&2); then
      return 0
    fi
    echo "setup: pip install failed (try $attempt of 3)" >&2
    extra=(--no-cache-dir)
    sleep $((attempt * 5))
  done
  echo "setup: pip install failed 3 times; check the network or the registry and rerun make setup" >&2
  return 1
}
stamp="$VENV/.requirements.sha256"
want=$(cat requirements.txt requirements-dev.txt pyproject.toml | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: installing pinned packages (torch is large: this takes a few minutes the first time)"
  pip_install -r requirements.txt -r requirements-dev.txt
  pip_install --no-deps -e .
  echo "$want" > "$stamp"
fi

# 3. Offline ImageNet MobileNetV2 weights into the cache, sha256-checked (no-op when present).
"$VENV/bin/airint" fetch-weights >/dev/null
echo "setup: ready ($VENV/bin/airint)"
