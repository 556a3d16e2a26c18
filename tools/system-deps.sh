#!/bin/sh
# System (Debian) packages the test suite uses beyond Python, installed idempotently.
# Called by `python3 run.py test`; does nothing (and touches no network) when all are there.
#   chromium         headless browser for the live-viewer test (driven by Playwright)
#   rt-tests         cyclictest, for the timing floor (benchmarks; optional in tests)
#   + .ci/install-vm.sh: qemu-system-x86, linux-image-amd64, busybox-static (vcan VM)
set -eu
here="$(cd "$(dirname "$0")/.." && pwd)"
PKGS="chromium rt-tests"
missing=""
for p in $PKGS; do
    if ! dpkg-query -W -f '${Status}\n' "$p" 2>/dev/null | grep -q '^install ok installed$'; then
        missing="$missing $p"
    fi
done
if [ -n "$missing" ]; then
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
        echo "system-deps: not root or no apt-get; missing$missing (their tests will skip)" >&2
    else
        echo "system-deps: installing$missing"
        export DEBIAN_FRONTEND=noninteractive
        # shellcheck disable=SC2086
        if ! apt-get install -y --no-install-recommends $missing >/dev/null; then
            apt-get update >/dev/null
            # shellcheck disable=SC2086
            apt-get install -y --no-install-recommends $missing >/dev/null
        fi
    fi
else
    echo "system-deps: already installed:$(printf ' %s' $PKGS)"
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    sh "$here/.ci/install-vm.sh" || echo "system-deps: VM packages not installed (the vcan VM test will skip)" >&2
fi
