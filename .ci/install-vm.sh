#!/bin/sh
# Install what tools/vcan_vm.py needs to boot its SocketCAN VM (Debian packages).
# Idempotent: does nothing (and touches no network) when everything is installed.
#   qemu-system-x86     qemu-system-x86_64 (TCG; KVM is not used)
#   linux-image-amd64   a Debian kernel with CAN, CAN_RAW, VCAN, 9p and virtio as modules
#   busybox-static      the initramfs's shell and tools
# (The harness writes the initramfs cpio itself: no cpio package needed.)
set -eu
PKGS="qemu-system-x86 linux-image-amd64 busybox-static"
missing=""
for p in $PKGS; do
    if ! dpkg-query -W -f '${Status}\n' "$p" 2>/dev/null | grep -q '^install ok installed$'; then
        missing="$missing $p"
    fi
done
if [ -z "$missing" ]; then
    echo "install-vm: already installed:$(printf ' %s' $PKGS)"
    exit 0
fi
if [ "$(id -u)" != 0 ]; then
    echo "install-vm: need root to apt-get install$missing" >&2
    exit 1
fi
echo "install-vm: installing$missing"
export DEBIAN_FRONTEND=noninteractive
# a fresh package index only when the cached one cannot find the packages
# shellcheck disable=SC2086
if ! apt-get install -y --no-install-recommends $missing; then
    apt-get update
    # shellcheck disable=SC2086
    apt-get install -y --no-install-recommends $missing
fi
echo "install-vm: done"
