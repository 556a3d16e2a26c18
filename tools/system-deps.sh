#!/bin/sh
# System (Debian) packages the test suite uses beyond Python, installed idempotently.
# Called by `python3 run.py test`; does nothing (and touches no network) when all are there.
#   chromium         headless browser for the live-viewer test (driven by Playwright)
#   rt-tests         cyclictest, for the timing floor (benchmarks; optional in tests)
#   + .ci/install-vm.sh: qemu-system-x86, linux-image-amd64, busybox-static, can-utils (vcan VM)
# Without root the tests that need them skip with one reason.
here="$(cd "$(dirname "$0")/.." && pwd)"
sh "$here/tools/apt-ensure.sh" system-deps chromium rt-tests || echo "system-deps: their tests will skip" >&2
sh "$here/.ci/install-vm.sh" || echo "system-deps: the vcan VM test will skip" >&2
exit 0
