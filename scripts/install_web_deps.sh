#!/usr/bin/env bash
# What the browser runtime's tests need (tests/test_web_runtime.py): Debian's chromium (never a
# playwright-downloaded browser: the test drives /usr/bin/chromium through playwright-core) and the
# pinned npm packages of sdk/web (onnxruntime-web, three, playwright-core) from its package-lock.json.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x /usr/bin/chromium ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  # other installers may hold the dpkg lock (scripts/install_cpp_deps.sh); wait for it instead of failing
  $SUDO apt-get -o DPkg::Lock::Timeout=600 update -qq
  $SUDO apt-get -o DPkg::Lock::Timeout=600 install -y -qq --no-install-recommends chromium
fi
command -v npm >/dev/null || { echo "install_web_deps: npm is missing (scripts/install_cpp_deps.sh installs it)" >&2; exit 1; }
# npm ci: exactly the locked versions, no lockfile rewrite; no browser downloads (playwright-core has none)
(cd sdk/web && npm ci --no-audit --no-fund --loglevel=error)
