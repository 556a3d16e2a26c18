#!/usr/bin/env python3
"""Run a command inside a throwaway qemu VM that has SocketCAN (vcan0, vcan1 FD).

The kernel of the development and CI machines is built without CAN, so the
SocketCAN tests (``tests/vcan``) cannot run natively there.  This harness boots
Debian's own kernel (``linux-image-amd64``: CAN, CAN_RAW, VCAN, 9p and virtio
as modules) under qemu with pure emulation (``-accel tcg``; KVM hangs on these
machines), from a tiny initramfs it generates (static busybox, the modules, an
``/init`` script).  The guest:

1. loads the modules in dependency order (from ``modules.dep``),
2. mounts the host's ``/`` read-only over 9p (virtio) and copies the command's
   script out of it,
3. mounts tmpfs where it must write (``/tmp``, ``/run``, ``/dev/shm``; never over
   the repository or the interpreter) and ``/proc``, ``/sys``, ``/dev``,
4. creates ``vcan0`` (classic CAN) and ``vcan1`` (mtu 72: CAN FD) and ``lo``,
5. chroots into the host root and runs the command, with the same interpreter
   and repository paths as on the host,
6. prints ``HDDHIL-VCAN-VM-EXIT=<status>`` on the serial console and powers off.

The host side reads the serial console (a file), streams it, and returns the
exit status, the command's summary line (the last pytest summary line it
printed) and the console log path.  No network device exists in the guest
(``-nic none``); nothing in the guest can write to the host.

The initramfs is cached, keyed by kernel version and a digest of its contents,
under ``$HDD_HIL_CACHE`` or ``~/.cache/hdd-hil/vcan-vm`` (``/var/tmp/hdd-hil-vcan-vm``
when the home cache is not writable).

Command line (``python tools/vcan_vm.py --help``)::

    python tools/vcan_vm.py                 # python -m pytest tests/vcan in the VM
    python tools/vcan_vm.py -- CMD ARGS...  # any command, run in the repository
    python tools/vcan_vm.py --check         # say whether a VM can be had, and why not

See docs/vcan-vm.md.
"""
from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import lzma
import os
import re
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

#: The repository this harness belongs to (derived, never hard-coded: CI clones elsewhere).
ROOT = Path(__file__).resolve().parents[1]
INSTALL_SCRIPT = ROOT / ".ci" / "install-vm.sh"

#: Modules the guest needs; their dependencies are added from modules.dep, in load order.
MODULES = ("virtio_pci", "9pnet_virtio", "9p", "can_raw", "vcan")
#: Directories the guest mounts a tmpfs on (unless the repository or interpreter lies below one).
TMPFS_DIRS = ("/tmp", "/run", "/var/tmp")
MARK = "HDDHIL-VCAN-VM"
FORMAT = 3  # bump when the initramfs layout or /init changes (part of the cache key)
DEFAULT_TIMEOUT_S = 480.0  # the VM part adds 4-5 minutes to CI on a quiet machine (2026-12-18: 290 s was cut short on a loaded one)
KEEP_RUNS = 10  # console logs of failed runs kept under the cache's logs/

_SUMMARY = re.compile(
    r"^=*\s*((?:\d+ (?:passed|failed|skipped|errors?|xfailed|xpassed|deselected|warnings?)(?:, )?)+"
    r" in [\d.]+s(?: \([^)]*\))?|no tests ran in [\d.]+s)\s*=*$"
)


# --- what the host has ----------------------------------------------------------
@dataclass(frozen=True)
class Kernel:
    version: str
    image: Path
    moddir: Path


def find_qemu() -> str | None:
    return shutil.which("qemu-system-x86_64")


def find_busybox() -> Path | None:
    """A *static* busybox (the initramfs has no libc)."""
    for cand in (Path("/bin/busybox"), Path("/usr/bin/busybox"), Path("/usr/lib/initramfs-tools/bin/busybox")):
        if cand.is_file() and _is_static_elf(cand):
            return cand
    return None


def _is_static_elf(path: Path) -> bool:
    """A 64-bit little-endian ELF without a PT_INTERP program header (no dynamic loader)."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
            if head[:6] != b"\x7fELF\x02\x01":
                return False
            phoff, = struct.unpack_from("<Q", head, 32)
            phentsize, phnum = struct.unpack_from("<HH", head, 54)
            f.seek(phoff)
            table = f.read(phentsize * phnum)
    except (OSError, struct.error):
        return False
    return all(struct.unpack_from("<I", table, i * phentsize)[0] != 3 for i in range(phnum))


def find_kernels() -> list[Kernel]:
    """Debian kernels under /boot whose modules include vcan, newest first."""
    found = []
    for image in Path("/boot").glob("vmlinuz-*"):
        version = image.name[len("vmlinuz-"):]
        moddir = Path("/lib/modules") / version
        if (moddir / "modules.dep").is_file() and _has_module(moddir, "vcan"):
            found.append(Kernel(version, image, moddir))
    return sorted(found, key=lambda k: _version_key(k.version), reverse=True)


def _version_key(v: str) -> list[object]:
    return [int(p) if p.isdigit() else p for p in re.split(r"[.\-+~]", v)]


def _has_module(moddir: Path, name: str) -> bool:
    try:
        return _module_graph(moddir)[1].get(_norm(name)) is not None
    except OSError:
        return False


def _norm(name: str) -> str:
    return name.replace("-", "_")


def _module_graph(moddir: Path) -> tuple[dict[str, list[str]], dict[str, str]]:
    """(path -> dependency paths, normalised name -> path) from modules.dep."""
    deps: dict[str, list[str]] = {}
    names: dict[str, str] = {}
    for line in (moddir / "modules.dep").read_text().splitlines():
        if ":" not in line:
            continue
        path, _, rest = line.partition(":")
        deps[path] = rest.split()
        base = Path(path).name
        base = base[: base.index(".ko")]
        names[_norm(base)] = path
    return deps, names


def _builtin(moddir: Path) -> set[str]:
    try:
        lines = (moddir / "modules.builtin").read_text().splitlines()
    except OSError:
        return set()
    return {_norm(Path(p).name.split(".ko")[0]) for p in lines}


def module_load_order(kernel: Kernel, wanted: Iterable[str] = MODULES) -> list[str]:
    """modules.dep paths to insmod, dependencies first; built-in modules are left out."""
    deps, names = _module_graph(kernel.moddir)
    builtin = _builtin(kernel.moddir)
    order: list[str] = []

    def visit(path: str, stack: tuple[str, ...] = ()) -> None:
        if path in order or path in stack:
            return
        # modules.dep lists a module's dependencies so that loading them in reverse works
        for dep in reversed(deps.get(path, [])):
            visit(dep, (*stack, path))
        order.append(path)

    for name in wanted:
        n = _norm(name)
        if n in names:
            visit(names[n])
        elif n not in builtin:
            raise FileNotFoundError(f"kernel {kernel.version} has no module {name} (not in modules.dep nor built in)")
    return order


def what_is_missing() -> list[str]:
    """Human-readable list of what a VM run lacks on this host (empty: it can run)."""
    missing = []
    if not find_qemu():
        missing.append("qemu-system-x86_64 (Debian package qemu-system-x86)")
    if not find_kernels():
        missing.append("a Debian kernel with the vcan module under /boot and /lib/modules (package linux-image-amd64)")
    if not find_busybox():
        missing.append("a static busybox (package busybox-static)")
    return missing


def install(log: Callable[[str], None] = print) -> str | None:
    """Run .ci/install-vm.sh (idempotent); None on success, else why not."""
    if not INSTALL_SCRIPT.is_file():
        return f"{INSTALL_SCRIPT} is missing"
    if os.geteuid() != 0:
        return "not root, cannot apt-get install"
    if not shutil.which("apt-get"):
        return "no apt-get on this host"
    try:
        r = subprocess.run(["sh", str(INSTALL_SCRIPT)], capture_output=True, text=True, timeout=900, check=False)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"{INSTALL_SCRIPT.name}: {exc}"
    for line in r.stdout.splitlines()[-3:]:
        log(line)
    if r.returncode:
        tail = (r.stderr.strip().splitlines() or r.stdout.strip().splitlines() or [f"exit {r.returncode}"])[-1]
        return f"{INSTALL_SCRIPT.name} failed: {tail}"
    return None


def availability(*, try_install: bool = False, log: Callable[[str], None] = print) -> tuple[bool, str]:
    """(True, kernel version) when a VM can be booted here, else (False, why not)."""
    missing = what_is_missing()
    if missing and try_install:
        why = install(log)
        missing = what_is_missing()
        if missing and why:
            return False, f"no VM: missing {'; '.join(missing)}; install: {why}"
    if missing:
        return False, f"no VM: missing {'; '.join(missing)}"
    return True, find_kernels()[0].version


# --- native vcan ------------------------------------------------------------------
def netdev_is_can(name: str) -> bool:
    dev = Path("/sys/class/net") / name
    try:
        return int((dev / "type").read_text()) == 280 and bool(int((dev / "flags").read_text(), 16) & 1)
    except (OSError, ValueError):
        return False


def ensure_vcan(name: str, mtu: int | None = None) -> str | None:
    """Make ``name`` an up vcan device (root: modprobe + ip link); None if it is, else why not.

    ``mtu`` (16 classic, 72 FD) is set only on a device created here."""
    if netdev_is_can(name):
        return None
    if os.geteuid() != 0:
        return f"no {name} and not root to create it"

    def run(*cmd: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=10, check=False)

    try:
        if not (Path("/sys/class/net") / name).exists():
            run("modprobe", "vcan")
            r = run("ip", "link", "add", "dev", name, "type", "vcan")
            if r.returncode:
                return f"`ip link add dev {name} type vcan`: {r.stderr.strip() or r.returncode}"
            if mtu:  # only on a device made here: never reconfigure someone else's
                run("ip", "link", "set", name, "mtu", str(mtu))
        r = run("ip", "link", "set", "up", name)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"cannot run ip/modprobe: {exc}"
    if r.returncode:
        return f"`ip link set up {name}`: {r.stderr.strip() or r.returncode}"
    return None if netdev_is_can(name) else f"{name} is not an up CAN device"


def native_vcan() -> tuple[bool, str]:
    """(True, how) when vcan0 exists (or was made) on this host; vcan1 FD is attempted too."""
    why = ensure_vcan("vcan0", mtu=16)  # classic CAN (vcan's own default mtu is 72, FD)
    if why:
        return False, why
    fd = ensure_vcan("vcan1", mtu=72)
    vcan1 = f"vcan1 mtu {_mtu('vcan1')}" if fd is None else f"vcan1: {fd}"
    return True, f"vcan0 up (mtu {_mtu('vcan0')}), {vcan1}"


def _mtu(name: str) -> str:
    try:
        return (Path("/sys/class/net") / name / "mtu").read_text().strip()
    except OSError:
        return "?"


# --- the initramfs ---------------------------------------------------------------
INIT = r"""#!/bin/busybox sh
# hdd-hil vcan VM /init (generated by tools/vcan_vm.py): see docs/vcan-vm.md
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev 2>/dev/null
M=@MARK@
out() { echo "$M $*" >/dev/console; }
die() { out "ERROR $*"; echo "$M-EXIT=125" >/dev/console; poweroff -f; echo o >/proc/sysrq-trigger; sleep 5; }
arg() { tr ' ' '\n' </proc/cmdline | sed -n "s/^$1=//p" | tail -n 1; }
for m in $(cat /lib/modules/load-order); do
    insmod "/lib/modules/$m" || die "insmod $m failed"
done
mkdir -p /mnt/root
ok=
for i in 1 2 3 4 5 6 7 8 9 10; do
    if mount -t 9p -o trans=virtio,version=9p2000.L,ro,cache=loose,msize=512000 hostroot /mnt/root; then ok=1; break; fi
    sleep 0.2
done
[ -n "$ok" ] || die "cannot mount the host root over 9p"
script=$(arg hddhil_script)
[ -f "/mnt/root$script" ] || die "no script $script on the host root"
cp "/mnt/root$script" /guest.sh || die "cannot copy $script"
R=/mnt/root
mount -t proc proc $R/proc || die "mount proc"
mount -t sysfs sys $R/sys || die "mount sysfs"
mount -t devtmpfs dev $R/dev || die "mount devtmpfs"
mkdir -p $R/dev/shm $R/dev/pts
mount -t tmpfs -o mode=1777 shm $R/dev/shm || die "mount /dev/shm"
mount -t devpts devpts $R/dev/pts 2>/dev/null
for d in $(arg hddhil_tmpfs | tr ',' ' '); do
    mount -t tmpfs -o mode=1777 tmp "$R$d" || die "mount tmpfs on $d"
done
mkdir -p $R/run/hdd-hil-vm
cp /guest.sh $R/run/hdd-hil-vm/guest.sh
ip link set lo up
ip link add dev vcan0 type vcan || die "ip link add vcan0"
ip link set vcan0 mtu 16 || die "vcan0 mtu 16"
ip link set up vcan0 || die "vcan0 up"
ip link add dev vcan1 type vcan || die "ip link add vcan1"
ip link set vcan1 mtu 72 || die "vcan1 mtu 72"
ip link set up vcan1 || die "vcan1 up"
out "READY uptime=$(cut -d' ' -f1 /proc/uptime) kernel=$(uname -r) vcan0=$(cat /sys/class/net/vcan0/mtu) vcan1=$(cat /sys/class/net/vcan1/mtu)"
chroot $R /bin/sh /run/hdd-hil-vm/guest.sh </dev/console >/dev/console 2>&1
rc=$?
echo "$M-EXIT=$rc uptime=$(cut -d' ' -f1 /proc/uptime)" >/dev/console
sync
poweroff -f
echo o >/proc/sysrq-trigger
sleep 10
"""


def _cpio_newc(entries: Sequence[tuple[str, int, bytes, tuple[int, int]]]) -> bytes:
    """A newc cpio archive of (name, mode, data, (rdev major, minor)); no cpio binary needed."""
    out = io.BytesIO()

    def pad() -> None:
        out.write(b"\0" * (-out.tell() % 4))

    for ino, (name, mode, data, (rmaj, rmin)) in enumerate([*entries, ("TRAILER!!!", 0, b"", (0, 0))], 1):
        raw = name.encode() + b"\0"
        fields = (ino, mode, 0, 0, 1, 0, len(data), 0, 0, rmaj, rmin, len(raw), 0)
        out.write(b"070701" + b"".join(b"%08X" % f for f in fields) + raw)
        pad()
        out.write(data)
        pad()
    return out.getvalue()


def _module_bytes(path: Path) -> bytes:
    data = path.read_bytes()
    if path.suffix == ".xz":
        return lzma.decompress(data)
    if path.suffix == ".gz":
        return gzip.decompress(data)
    if path.suffix == ".zst":
        return subprocess.run(["zstd", "-dc", str(path)], capture_output=True, check=True).stdout
    return data


def cache_dir() -> Path:
    env = os.environ.get("HDD_HIL_CACHE")
    cands = [Path(env)] if env else []
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    cands += [base / "hdd-hil" / "vcan-vm", Path("/var/tmp") / f"hdd-hil-vcan-vm-{os.geteuid()}"]
    for c in cands:
        try:
            c.mkdir(parents=True, exist_ok=True)
            if os.access(c, os.W_OK):
                return c
        except OSError:
            continue
    raise OSError(f"no writable cache directory among {', '.join(map(str, cands))}")


def build_initramfs(kernel: Kernel, busybox: Path | None = None) -> tuple[Path, bool]:
    """The cached initramfs for ``kernel`` (path, built now?)."""
    busybox = busybox or find_busybox()
    if busybox is None:
        raise FileNotFoundError("no static busybox (install busybox-static)")
    order = module_load_order(kernel)
    init = INIT.replace("@MARK@", MARK).encode()
    bb = busybox.read_bytes()
    key = hashlib.sha256()
    for part in (str(FORMAT).encode(), kernel.version.encode(), init, bb):
        key.update(hashlib.sha256(part).digest())
    for p in order:
        st = (kernel.moddir / p).stat()
        key.update(f"{p}:{st.st_size}:{st.st_mtime_ns}".encode())
    out = cache_dir() / f"initramfs-{kernel.version}-{key.hexdigest()[:12]}.cpio"
    if out.is_file():
        return out, False
    dirs = ("bin", "dev", "proc", "sys", "mnt", "lib", "lib/modules", "tmp")
    entries = [(d, 0o040755, b"", (0, 0)) for d in dirs]
    entries.append(("dev/console", 0o020600, b"", (5, 1)))
    entries.append(("bin/busybox", 0o100755, bb, (0, 0)))
    entries.append(("init", 0o100755, init, (0, 0)))
    names = []
    for i, p in enumerate(order):
        name = f"{i:02d}-{Path(p).name.split('.ko')[0]}.ko"
        names.append(name)
        entries.append((f"lib/modules/{name}", 0o100644, _module_bytes(kernel.moddir / p), (0, 0)))
    entries.append(("lib/modules/load-order", 0o100644, ("\n".join(names) + "\n").encode(), (0, 0)))
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=".initramfs-")
    with os.fdopen(fd, "wb") as f:
        f.write(_cpio_newc(entries))
    os.replace(tmp, out)
    for old in out.parent.glob(f"initramfs-{kernel.version}-*.cpio"):
        if old != out:
            old.unlink(missing_ok=True)
    return out, True


# --- running -------------------------------------------------------------------------
@dataclass
class VMResult:
    """What came back from the guest."""

    status: int | None  #: the command's exit status; None when the guest never reported one
    summary: str | None  #: last pytest summary line (else the last line the command printed)
    console_log: Path  #: the guest's serial console, as written
    kernel: str
    boot_s: float | None  #: qemu start to the guest's READY line (host wall time)
    total_s: float  #: qemu start to qemu exit (host wall time)
    initramfs_built: bool
    timed_out: bool = False
    error: str | None = None  #: the guest's own ERROR line, or why the run failed
    ready: str | None = None  #: the guest's READY line
    qemu_status: int | None = None
    command: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status == 0

    def describe(self) -> str:
        boot = f"{self.boot_s:.1f} s" if self.boot_s is not None else "n/a"
        state = "timed out" if self.timed_out else f"exit {self.status}"
        return (f"vcan VM (kernel {self.kernel}, qemu TCG): {state}; boot {boot}, total {self.total_s:.1f} s"
                f"{'; initramfs built' if self.initramfs_built else '; initramfs cached'}")


def _tmpfs_dirs(keep: Iterable[Path]) -> list[str]:
    """TMPFS_DIRS minus any that would hide a path the command reads."""
    keep = [Path(os.path.realpath(p)) for p in keep]
    return [d for d in TMPFS_DIRS if Path(d).is_dir() and not any(k == Path(d) or Path(d) in k.parents for k in keep)]


def _guest_script(argv: Sequence[str], cwd: Path, env: Mapping[str, str], tmpdir: str) -> str:
    lines = ["# generated by tools/vcan_vm.py", "set -u", f"mkdir -p {shlex.quote(tmpdir)}/home",
             f"cd {shlex.quote(str(cwd))} || exit 126"]
    full = {
        "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": f"{tmpdir}/home",
        "TMPDIR": tmpdir,
        "LANG": "C.UTF-8",
        "TERM": "dumb",
        "COLUMNS": "120",
        "PYTHONDONTWRITEBYTECODE": "1",
        "PYTHONUNBUFFERED": "1",
        "MPLBACKEND": "Agg",
        "HDD_HIL_VCAN_VM": "1",
        # the plant's numba kernel runs as the plain Python it is written in: compiling it under
        # TCG emulation takes minutes, and the guest cannot use the host's cache (read-only tree,
        # another CPU model); the guest tests the SocketCAN path, the host tests the compiled one
        "NUMBA_DISABLE_JIT": "1",
        **env,
    }
    exports = " ".join(f"{k}={shlex.quote(v)}" for k, v in full.items())
    lines.append(f"exec env -i {exports} {shlex.join(argv)}")
    return "\n".join(lines) + "\n"


def pytest_argv(python: str | None = None, *targets: str, extra: Sequence[str] = ()) -> list[str]:
    """``python -m pytest`` for the guest: no cache provider, no colour, no bytecode."""
    return [python or sys.executable, "-m", "pytest", *(targets or ("tests/vcan",)), "-p", "no:cacheprovider",
            "--color=no", "-rs", *extra]


def run_in_vm(
    argv: Sequence[str] | None = None,
    *,
    cwd: Path = ROOT,
    env: Mapping[str, str] | None = None,
    timeout: float = DEFAULT_TIMEOUT_S,
    memory_mb: int = 1536,
    cpus: int = 2,
    echo: Callable[[str], None] | None = None,
    log_dir: Path | None = None,
) -> VMResult:
    """Boot the VM, run ``argv`` (default: pytest tests/vcan) in ``cwd``, power off.

    ``echo`` gets each guest console line as it arrives.  The console log is
    kept under ``log_dir`` (default: the cache's ``logs/``); delete it on
    success if you do not want it.
    """
    qemu = find_qemu()
    kernels = find_kernels()
    if not qemu or not kernels:
        raise FileNotFoundError("; ".join(what_is_missing()) or "no qemu or kernel")
    kernel = kernels[0]
    argv = list(argv) if argv else pytest_argv()
    initrd, built = build_initramfs(kernel)
    logs = log_dir or cache_dir() / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    for old in sorted(logs.glob("run-*"))[:-KEEP_RUNS]:  # kept logs of earlier failures: the newest few
        shutil.rmtree(old, ignore_errors=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = Path(tempfile.mkdtemp(prefix=f"run-{stamp}-", dir=logs))
    console = run_dir / "console.log"
    tmpfs = _tmpfs_dirs([cwd, ROOT, Path(argv[0]).parent, Path(sys.prefix), Path(sys.base_prefix)])
    tmpdir = "/tmp" if "/tmp" in tmpfs else f"{tmpfs[0]}/hdd-hil-tmp" if tmpfs else "/dev/shm"
    script = run_dir / "guest.sh"
    script.write_text(_guest_script(argv, cwd, env or {}, tmpdir))
    for p in (script, initrd):
        if " " in str(p) or "," in str(p):
            raise ValueError(f"{p}: the VM harness needs paths without spaces or commas")
    append = " ".join([
        "console=ttyS0", "quiet", "loglevel=3", "panic=1", "rdinit=/init", "nokaslr", "tsc=reliable",
        f"hddhil_script={script}", f"hddhil_tmpfs={','.join(tmpfs) or '-'}".replace("=-", "="),
    ])
    cmd = [
        qemu, "-accel", "tcg", "-cpu", "max", "-smp", str(cpus), "-m", str(memory_mb),
        "-nodefaults", "-no-user-config", "-display", "none", "-monitor", "none", "-no-reboot",
        "-nic", "none",
        "-serial", f"file:{console}",
        "-kernel", str(kernel.image), "-initrd", str(initrd), "-append", append,
        "-virtfs", "local,path=/,mount_tag=hostroot,security_model=passthrough,readonly=on,multidevs=remap",
        *shlex.split(os.environ.get("HDD_HIL_VM_QEMU_ARGS", "")),  # debugging aid: extra qemu options
    ]
    (run_dir / "qemu-cmdline").write_text(shlex.join(cmd) + "\n")
    start = time.monotonic()
    boot_s = None
    timed_out = False
    ready = error = None
    status = None
    seen = 0
    buf = ""
    lines: list[str] = []
    with open(run_dir / "qemu.stderr", "w") as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=err, stderr=err)
        try:
            while True:
                done = proc.poll() is not None
                try:
                    with open(console, "rb") as f:
                        f.seek(seen)
                        chunk = f.read()
                except FileNotFoundError:
                    chunk = b""
                seen += len(chunk)
                buf += chunk.decode("utf-8", "replace")
                *complete, buf = buf.split("\n")
                if done and buf:
                    complete.append(buf)
                    buf = ""
                for raw in complete:
                    line = raw.replace("\r", "")
                    lines.append(line)
                    if echo:
                        echo(line)
                    if line.startswith(f"{MARK} READY") and boot_s is None:
                        boot_s = time.monotonic() - start
                        ready = line[len(MARK) + 1:]
                    elif line.startswith(f"{MARK} ERROR"):
                        error = line[len(MARK) + 1:]
                    elif line.startswith(f"{MARK}-EXIT="):
                        status = int(line.split("=", 1)[1].split()[0])
                if done:
                    break
                if time.monotonic() - start > timeout:
                    timed_out = True
                    proc.kill()
                    proc.wait()
                    continue
                time.sleep(0.05)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    total = time.monotonic() - start
    summary = _summary(lines)
    if status is None and error is None:
        qerr = (run_dir / "qemu.stderr").read_text().strip().splitlines()
        error = (f"timed out after {timeout:.0f} s" if timed_out
                 else f"qemu exited {proc.returncode} without a status" + (f": {qerr[-1]}" if qerr else ""))
    return VMResult(status=status, summary=summary, console_log=console, kernel=kernel.version, boot_s=boot_s,
                    total_s=total, initramfs_built=built, timed_out=timed_out, error=error, ready=ready,
                    qemu_status=proc.returncode, command=list(argv))


def _summary(lines: Sequence[str]) -> str | None:
    """The last pytest summary line, else the last line the command printed."""
    out = list(lines)
    for i, line in enumerate(out):
        if line.startswith(f"{MARK} READY"):
            out = out[i + 1:]
            break
    for i, line in enumerate(out):
        if line.startswith(f"{MARK}-EXIT="):
            out = out[:i]
            break
    for line in reversed(out):
        m = _SUMMARY.match(line.strip())
        if m:
            return m.group(1)
    for line in reversed(out):
        if line.strip() and not line.startswith(MARK):
            return line.strip()
    return None


def discard_log(result: VMResult) -> None:
    """Remove a run's directory (console log, script) after a successful run."""
    shutil.rmtree(result.console_log.parent, ignore_errors=True)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Run a command (default: pytest tests/vcan) in a vcan qemu VM.")
    ap.add_argument("--check", action="store_true", help="say whether a VM can be had here, and exit")
    ap.add_argument("--install", action="store_true", help="run .ci/install-vm.sh first if anything is missing")
    ap.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds (default %(default)s)")
    ap.add_argument("--quiet", action="store_true", help="do not stream the guest console")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD ARGS... (run in the repository)")
    args = ap.parse_args(argv)
    ok, what = availability(try_install=args.install)
    if args.check or not ok:
        print(f"vcan VM: {'available, kernel ' + what if ok else what}")
        return 0 if ok else 1
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:  # the project's venv when there is one: the interpreter that has the dependencies
        venv = ROOT / ".venv" / "bin" / "python"
        command = pytest_argv(str(venv) if venv.exists() else sys.executable)
    result = run_in_vm(command, timeout=args.timeout, echo=None if args.quiet else (lambda s: print(f"[vm] {s}")))
    print(result.describe())
    print(f"summary: {result.summary}")
    if not result.ok:
        print(f"guest console log kept: {result.console_log}" + (f" ({result.error})" if result.error else ""))
        return result.status if result.status else 1
    discard_log(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
