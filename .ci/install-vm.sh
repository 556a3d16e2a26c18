#!/bin/sh
# Install what tools/vcan_vm.py needs to boot its SocketCAN VM (Debian packages).
# Idempotent: does nothing (and touches no network) when everything is installed.
#   qemu-system-x86     qemu-system-x86_64 (TCG; KVM is not used)
#   linux-image-amd64   a Debian kernel with CAN, CAN_RAW, VCAN, 9p and virtio as modules
#   busybox-static      the initramfs's shell and tools
#   can-utils           cansend/candump (RTR and short frames on vcan0) and canbusload (the wire model's
#                       check, tests/vcan/test_canbusload.py), run in the guest from the host's root
# (The harness writes the initramfs cpio itself: no cpio package needed.)
set -eu
exec sh "$(dirname "$0")/../tools/apt-ensure.sh" install-vm qemu-system-x86 linux-image-amd64 busybox-static can-utils
