"""SocketCAN tests: run natively where vcan0 exists, else inside the qemu VM (tests/test_vcan_vm.py)."""
