#!/usr/bin/env bash
# Idempotent set-up: a Vulkan software renderer SAPIEN accepts, and the project's virtualenv at .venv.
# A second run with nothing changed only checks two stamps and returns in well under a second.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PYTHON="${PYTHON:-python3}"
MIN_MESA="24.3"
log() { echo "[gm-rl setup] $*" >&2; }

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"
  elif command -v sudo >/dev/null; then sudo "$@"
  else log "need root to run: $*"; exit 1; fi
}

mesa_ok() {
  # SAPIEN refuses Mesa 22.x lavapipe (no VK_KHR_external_semaphore_fd); Mesa >= 24.3 works.
  local v
  v="$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)"
  [ -n "$v" ] && [ -e /usr/share/vulkan/icd.d/lvp_icd.json ] && dpkg-query -W libvulkan1 >/dev/null 2>&1 \
    && dpkg --compare-versions "$v" ge "$MIN_MESA"
}

install_mesa() {
  local codename
  codename="$(. /etc/os-release && echo "${VERSION_CODENAME:-}")"
  log "installing Mesa >= $MIN_MESA lavapipe (Vulkan on the CPU) for $codename"
  if [ "$codename" = bookworm ]; then
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
        | as_root tee /etc/apt/sources.list.d/gm-rl-backports.sources >/dev/null
    fi
    as_root apt-get update -q
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q -t bookworm-backports mesa-vulkan-drivers libvulkan1
  else
    as_root apt-get update -q
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q mesa-vulkan-drivers libvulkan1
  fi
  mesa_ok || { log "Mesa lavapipe >= $MIN_MESA still missing after install"; exit 1; }
}

if command -v dpkg-query >/dev/null; then
  mesa_ok || install_mesa
else
  log "not a Debian system: install a Vulkan driver yourself (Mesa >= $MIN_MESA lavapipe on CPU)"
fi

# One installer at a time: concurrent callers (parallel test runs, several shells) wait here.
mkdir -p .venv
exec 9>.venv/.gm-setup-lock
flock 9
STAMP_FILE=.venv/.gm-setup-stamp
STAMP="$(cat setup.cfg pyproject.toml requirements/constraints.txt scripts/setup.sh | sha256sum | cut -d' ' -f1)"
if [ -x .venv/bin/python ] && [ "$(cat "$STAMP_FILE" 2>/dev/null)" = "$STAMP" ]; then
  exit 0
fi
[ -x .venv/bin/python ] || { log "creating .venv with $PYTHON"; "$PYTHON" -m venv .venv; }
log "installing Python packages into .venv (first run: a few minutes)"
.venv/bin/python -m pip install -q --upgrade pip setuptools wheel 2>&1 | grep -v "is ignored" || true
# torch first and pinned: the CPU wheel 2.13.0 lies on this machine's disk; an unpinned torch would
# pull a multi-GB CUDA build from the registry.
.venv/bin/python -m pip install -q "torch==2.13.0" 2>&1 | grep -v "is ignored" || true
.venv/bin/python -m pip install -q -c requirements/constraints.txt -e ".[dev]" 2>&1 | grep -v "is ignored" || true
.venv/bin/python -c "import torch, torchrl, tensordict, mani_skill, sapien, gm_rl" \
  || { log "import check failed after install"; exit 1; }
echo "$STAMP" > "$STAMP_FILE"
log "ready"
