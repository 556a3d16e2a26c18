#!/bin/sh
# apt-ensure.sh LABEL PKG...: install the Debian packages that are missing, idempotently.
# Does nothing (and touches no network) when all are installed; refreshes the package
# index only when the cached one cannot find them. Exit 1 when something is missing and
# this is not root or there is no apt-get.
set -eu
label="$1"; shift
missing=""
for p in "$@"; do
    if ! dpkg-query -W -f '${Status}\n' "$p" 2>/dev/null | grep -q '^install ok installed$'; then
        missing="$missing $p"
    fi
done
if [ -z "$missing" ]; then
    echo "$label: already installed:$(printf ' %s' "$@")"
    exit 0
fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "$label: need root and apt-get to install$missing" >&2
    exit 1
fi
echo "$label: installing$missing"
export DEBIAN_FRONTEND=noninteractive
# shellcheck disable=SC2086
if ! apt-get install -y --no-install-recommends $missing >/dev/null; then
    apt-get update >/dev/null
    # shellcheck disable=SC2086
    apt-get install -y --no-install-recommends $missing >/dev/null
fi
echo "$label: done"
