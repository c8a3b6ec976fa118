#!/usr/bin/env python3
"""Run a command inside a throw-away QEMU VM that has a ``vcan0`` SocketCAN interface.

The host kernel of the project's machines (and CI) has no CAN support, so this runner boots
the stock Debian kernel from ``/boot`` under QEMU's software emulation, with the host's root
filesystem shared read-only over 9p, loads ``vcan``/``can_raw`` (and ``can_bcm``), brings up
``vcan0``, runs COMMAND in the same working directory and exits with COMMAND's exit code.

Usage::

    python3 tools/can_vm.py [--timeout S] [--mem MB] [--cpus N] [--env KEY=VALUE ...]
                            [--cwd DIR] [--results DIR] [--verbose] [--check] -- COMMAND [ARGS...]

Inside the guest:

* everything runs as root, with the host's ``PATH`` (and ``LANG``, ``LC_ALL``, ``TZ``, ``CI``,
  ``VIRTUAL_ENV``, ``PYTHONPATH`` when set), ``HOME=/root``, ``PENDULUM_HIL_IN_VM=1``,
  ``PENDULUM_HIL_RESULTS=<results dir>`` and the ``--env`` values; stdin is ``/dev/null``;
* the host root is read-only; ``/etc``, ``/root``, ``/tmp``, ``/var`` and the working directory
  are overlaid with tmpfs, so writes there succeed but are thrown away with the VM;
* the results directory (``--results``, default a fresh temporary directory) is a second,
  writable 9p share mounted at the same path: files written there (a junit xml, logs) stay on
  the host. Its path is printed at the end when the default one is non-empty;
* the VM has no network device at all.

Exit codes: COMMAND's own; 3 when a prerequisite is missing on the host (no VM possible);
124 on timeout (QEMU is killed); 125 when the VM failed before or around COMMAND (boot or
``vcan0`` set-up failed, no exit marker); 130/143 when interrupted by SIGINT/SIGTERM.

Kernel and initramfs are built once and cached in ``$XDG_CACHE_HOME/pendulum-hil/can-vm/``
(default ``~/.cache/...``), keyed by kernel version and this script's hash.
"""

from __future__ import annotations

import argparse
import contextlib
import gzip
import hashlib
import lzma
import os
import re
import secrets
import select
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

EXIT_MISSING = 3
EXIT_TIMEOUT = 124
EXIT_VM_FAILED = 125
BOOT_MODULES = ("virtio_pci", "virtio_mmio", "9pnet_virtio", "9p", "overlay")
CAN_MODULES = ("vcan", "can", "can_raw")
OPTIONAL_MODULES = ("can_bcm",)
OVERLAY_DIRS = ("/etc", "/root", "/tmp", "/var")
PASSED_ENV = ("PATH", "LANG", "LC_ALL", "TZ", "CI", "VIRTUAL_ENV", "PYTHONPATH")
MSIZE = 512000  # the largest 9p message size the virtio transport accepts
START_RE = re.compile(rb"@@can-vm-start ([0-9a-f]+)@@")
EXIT_RE = re.compile(rb"@@can-vm-exit ([0-9a-f]+) (\d+)@@")

# PID 1 of the initramfs (busybox sh). It mounts the host root, then sources the per-run
# "config" written by the host, which calls the hil_* functions below and sets NONCE.
INIT_SCRIPT = r"""#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
fail() { echo "can-vm-init: $*"; sync; poweroff -f; echo o > /proc/sysrq-trigger; }
while read -r m; do insmod "$m" || fail "insmod $m failed"; done < /modules.list
ip link set up dev lo
ip link add dev vcan0 type vcan && ip link set up dev vcan0 || fail "cannot bring up vcan0"
run=
for a in $(cat /proc/cmdline); do case "$a" in hil.run=*) run="${a#hil.run=}";; esac; done
opts="trans=virtio,version=9p2000.L,msize=@MSIZE@"
mount -t 9p -o "ro,cache=loose,$opts" hostroot /newroot || fail "cannot mount the host root"
mount -t tmpfs -o mode=0755 ovl /ovl
n=0
hil_overlay() {
  n=$((n + 1)); mkdir -p "/ovl/$n/u" "/ovl/$n/w"
  mount -t overlay -o "lowerdir=/newroot$1,upperdir=/ovl/$n/u,workdir=/ovl/$n/w" "ovl$n" \
    "/newroot$1" || fail "cannot overlay $1"
}
hil_results() { mount -t 9p -o "$opts" results "/newroot$1" || fail "cannot mount $1"; }
. "/newroot$run/config" || fail "cannot read $run/config"
mount -t proc proc /newroot/proc
mount -t sysfs sys /newroot/sys
mount -t devtmpfs dev /newroot/dev
mkdir -p /newroot/dev/pts /newroot/dev/shm
mount -t devpts -o gid=5,mode=620,ptmxmode=666 devpts /newroot/dev/pts
mount -t tmpfs -o mode=1777 shm /newroot/dev/shm
mount -t tmpfs -o mode=0755 run /newroot/run
hostname can-vm
printf '#!/bin/sh\nexec chroot /newroot /sbin/modprobe "$@"\n' > /bin/host-modprobe
chmod 755 /bin/host-modprobe
echo /bin/host-modprobe > /proc/sys/kernel/modprobe  # module autoloading uses the host's kmod
chroot /newroot /bin/sh "$run/command.sh"
rc=$?
sync
echo "@@can-vm-exit $NONCE $rc@@"
poweroff -f
echo o > /proc/sysrq-trigger
""".replace("@MSIZE@", str(MSIZE))


def log(message: str) -> None:
    """Print one ``can-vm:`` line on stderr."""
    print(f"can-vm: {message}", file=sys.stderr, flush=True)


def modprobe_paths(version: str, module: str) -> list[str]:
    """Return the module files to load, dependencies first, for ``module`` of kernel ``version``.

    Raises ``LookupError`` when modprobe does not know the module.
    """
    result = subprocess.run(
        ["modprobe", "-S", version, "--show-depends", module], capture_output=True, text=True, check=False
    )
    if result.returncode != 0:
        raise LookupError(result.stderr.strip() or f"module {module} not found")
    return [line.split()[1] for line in result.stdout.splitlines() if line.startswith("insmod ")]


def is_static_elf(path: Path) -> bool:
    """Tell whether ``path`` is a 64-bit ELF executable without a program interpreter."""
    try:
        data = path.read_bytes()
    except OSError:
        return False
    if data[:5] != b"\x7fELF\x02":
        return False
    order = "<" if data[5] == 1 else ">"
    (phoff,) = struct.unpack_from(order + "Q", data, 32)
    phentsize, phnum = struct.unpack_from(order + "HH", data, 54)
    types = (struct.unpack_from(order + "I", data, phoff + i * phentsize)[0] for i in range(phnum))
    return 3 not in types  # PT_INTERP


def find_prerequisites() -> tuple[dict[str, str], list[str], list[str]]:
    """Look for everything the VM needs on the host.

    Returns ``(found, problems, packages)``: what was found (name to path or version), the
    problems in words, and the Debian packages that would fix them.
    """
    found: dict[str, str] = {}
    problems: list[str] = []
    packages: list[str] = []

    def missing(problem: str, package: str) -> None:
        problems.append(f"{problem} (Debian package {package})")
        if package not in packages:
            packages.append(package)

    qemu = shutil.which("qemu-system-x86_64")
    if qemu:
        found["qemu"] = qemu
    else:
        missing("qemu-system-x86_64 not found", "qemu-system-x86")
    busybox = next((p for p in (Path("/bin/busybox"), Path("/usr/bin/busybox")) if is_static_elf(p)), None)
    if busybox:
        found["busybox"] = str(busybox)
    else:
        missing("no statically linked busybox", "busybox-static")
    if shutil.which("modprobe") is None:
        missing("modprobe not found", "kmod")
    kernels = sorted(Path("/boot").glob("vmlinuz-*"), key=lambda p: natural_key(p.name), reverse=True)
    for kernel in kernels:
        version = kernel.name.removeprefix("vmlinuz-")
        if os.access(kernel, os.R_OK) and kernel_modules(version) >= {
            m.replace("-", "_") for m in BOOT_MODULES + CAN_MODULES
        }:
            found["kernel"], found["version"] = str(kernel), version
            break
    else:
        missing(
            "no readable /boot/vmlinuz-* with /lib/modules/<version> holding " + ", ".join(BOOT_MODULES + CAN_MODULES),
            "linux-image-amd64",
        )
    return found, problems, packages


def kernel_modules(version: str) -> set[str]:
    """Return the names of the modules (loadable or built in) of kernel ``version``."""
    names = set()
    for index in ("modules.dep", "modules.builtin"):
        try:
            lines = Path("/lib/modules", version, index).read_text().splitlines()
        except OSError:
            continue
        for line in lines:
            name = line.split(":", 1)[0].rsplit("/", 1)[-1]
            names.add(re.sub(r"\.ko(\.\w+)?$", "", name).replace("-", "_"))
    return names


def natural_key(text: str) -> list[object]:
    """Sort key that orders embedded numbers numerically (6.1.0-10 after 6.1.0-9)."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def extract_vmlinux(bzimage: bytes) -> bytes | None:
    """Return the uncompressed ELF kernel embedded in a bzImage, or None if not found."""
    for magic, unpack in (
        (b"\xfd7zXZ\x00", lambda d: lzma.LZMADecompressor().decompress(d)),
        (b"\x1f\x8b\x08", lambda d: zlib.decompressobj(31).decompress(d)),
    ):
        start = bzimage.find(magic)
        while start != -1:
            try:
                elf = unpack(bzimage[start:])
            except (lzma.LZMAError, zlib.error):
                elf = b""
            if elf[:4] == b"\x7fELF":
                return elf
            start = bzimage.find(magic, start + 1)
    return None


def cpio_entry(name: str, mode: int, data: bytes = b"", rdev: tuple[int, int] = (0, 0), ino: int = 0) -> bytes:
    """Encode one entry of a "newc" cpio archive."""
    encoded = name.encode() + b"\0"
    fields = (ino, mode, 0, 0, 1, 0, len(data), 0, 0, rdev[0], rdev[1], len(encoded), 0)
    header = b"070701" + b"".join(b"%08x" % field for field in fields)
    pad = b"\0" * (-(len(header) + len(encoded)) % 4)
    return header + encoded + pad + data + b"\0" * (-len(data) % 4)


def read_module(path: str) -> tuple[str, bytes]:
    """Read a kernel module, decompressing .xz/.gz/.zst; return its uncompressed path and bytes."""
    raw = Path(path).read_bytes()
    if path.endswith(".xz"):
        return path[:-3], lzma.decompress(raw)
    if path.endswith(".gz"):
        return path[:-3], gzip.decompress(raw)
    if path.endswith(".zst"):
        out = subprocess.run(["zstd", "-dc", path], capture_output=True, check=True).stdout
        return path[:-4], out
    return path, raw


def build_initramfs(version: str, busybox: str) -> bytes:
    """Build the initramfs: static busybox, /init, the modules for the 9p root and for CAN."""
    modules: list[str] = []
    for module in BOOT_MODULES + CAN_MODULES + OPTIONAL_MODULES:
        try:
            modules += [p for p in modprobe_paths(version, module) if p not in modules]
        except LookupError:
            if module not in OPTIONAL_MODULES:
                raise
    entries: dict[str, tuple[int, bytes, tuple[int, int]]] = {}

    def add_dirs(path: str) -> None:
        parts = path.strip("/").split("/")
        for i in range(1, len(parts) + 1):
            entries.setdefault("/".join(parts[:i]), (0o40755, b"", (0, 0)))

    for directory in ("bin", "dev", "proc", "sys", "newroot", "ovl"):
        add_dirs(directory)
    entries["dev/console"] = (0o20600, b"", (5, 1))
    entries["bin/busybox"] = (0o100755, Path(busybox).read_bytes(), (0, 0))
    entries["init"] = (0o100755, INIT_SCRIPT.encode(), (0, 0))
    listed = []
    for path in modules:
        name, data = read_module(path)
        add_dirs(os.path.dirname(name))
        entries[name.lstrip("/")] = (0o100644, data, (0, 0))
        listed.append(name)
    entries["modules.list"] = (0o100644, ("\n".join(listed) + "\n").encode(), (0, 0))
    archive = [
        cpio_entry(name, mode, data, rdev, ino)
        for ino, (name, (mode, data, rdev)) in enumerate(sorted(entries.items()), 1)
    ]
    return b"".join(archive) + cpio_entry("TRAILER!!!", 0)


def cache_root() -> Path:
    """Return the cache directory of this tool."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    return Path(base, "pendulum-hil", "can-vm").resolve()


def prepare_boot_files(found: dict[str, str]) -> tuple[Path, Path]:
    """Return (kernel, initramfs) paths, building and caching them on first use."""
    version, kernel = found["version"], Path(found["kernel"])
    digest = hashlib.sha256(Path(__file__).read_bytes())
    for path in (kernel, Path(found["busybox"])):
        stat = path.stat()
        digest.update(f"{path}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    entry = cache_root() / f"{version}-{digest.hexdigest()[:12]}"
    initrd, vmlinux = entry / "initramfs.cpio", entry / "vmlinux"
    if not initrd.exists():
        entry.mkdir(parents=True, exist_ok=True)
        for old in entry.parent.iterdir():  # drop entries of older scripts or kernels
            if old.is_dir() and old.name != "runs" and old != entry:
                shutil.rmtree(old, ignore_errors=True)
        config = Path(f"/boot/config-{version}")
        pvh = config.exists() and "CONFIG_PVH=y" in config.read_text(errors="replace")
        elf = extract_vmlinux(kernel.read_bytes()) if pvh else None
        if elf is not None:
            write_atomic(vmlinux, elf)
        else:
            log(f"could not extract an uncompressed PVH kernel from {kernel}; booting the bzImage (about 3 s slower)")
        write_atomic(initrd, build_initramfs(version, found["busybox"]))
    return (vmlinux if vmlinux.exists() else kernel), initrd


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_bytes(data)
    tmp.replace(path)


def write_run_files(run_dir: Path, command: list[str], cwd: str, results: str, env: dict[str, str], nonce: str) -> None:
    """Write the guest's mount plan (``config``) and the command script (``command.sh``)."""
    q = shlex.quote
    mounts = [(d, "hil_overlay") for d in map(os.path.realpath, OVERLAY_DIRS) if os.path.isdir(d)]
    real_cwd = os.path.realpath(cwd)
    under = [d for d, _ in mounts] + [results]
    if real_cwd != "/" and not any(real_cwd == d or real_cwd.startswith(d + "/") for d in under):
        if "," in real_cwd or ":" in real_cwd:
            log(f"not overlaying {real_cwd} (',' or ':' in the path): it stays read-only")
        else:
            mounts.append((real_cwd, "hil_overlay"))
    mounts.append((results, "hil_results"))
    mounts.sort(key=lambda item: item[0].count("/"))
    config = [f"NONCE={nonce}"] + [f"{func} {q(path)}" for path, func in mounts]
    (run_dir / "config").write_text("\n".join(config) + "\n")
    script = f"""# written by can_vm.py for one run
cd {q(cwd)} || exit 125
echo "@@can-vm-start {nonce}@@"
exec env -i -- {" ".join(q(f"{k}={v}") for k, v in env.items())} {shlex.join(command)} </dev/null
"""
    (run_dir / "command.sh").write_text(script)


def qemu_command(
    found: dict[str, str], kernel: Path, initrd: Path, run_dir: Path, results: str, mem: int, cpus: int, verbose: bool
) -> list[str]:
    """Return the QEMU command line: software emulation, no network, serial on stdio."""

    def share(tag: str, path: str, extra: str) -> list[str]:
        escaped = path.replace(",", ",,")
        return [
            "-fsdev",
            f"local,id={tag},path={escaped},security_model=none,multidevs=remap{extra}",
            "-device",
            f"virtio-9p-pci,fsdev={tag},mount_tag={tag}",
        ]

    noise = "loglevel=7" if verbose else "quiet loglevel=0"
    append = f"console=ttyS0 {noise} panic=-1 rdinit=/init mitigations=off hil.run={run_dir}"
    fixed = "-accel tcg,thread=multi -cpu max -machine q35 -nodefaults -nic none -nographic"
    fixed += " -serial stdio -monitor none -no-reboot"
    return [
        found["qemu"],
        *fixed.split(),
        *("-m", str(mem), "-smp", str(cpus)),
        *("-kernel", str(kernel), "-initrd", str(initrd), "-append", append),
        *share("hostroot", "/", ",readonly=on"),
        *share("results", results, ""),
    ]


def die_with_parent() -> None:
    """In the QEMU child: ask the kernel to SIGKILL it if this script dies (PR_SET_PDEATHSIG)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


def raise_interrupt(signum: int, _frame: object) -> None:
    """Signal handler turning SIGINT and SIGTERM into KeyboardInterrupt, so cleanup runs."""
    raise KeyboardInterrupt(signum)


def run_vm(argv: list[str], nonce: str, timeout: float, verbose: bool) -> int:
    """Start QEMU, stream the guest's output to stdout and return the guest command's code."""
    started = time.monotonic()
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, preexec_fn=die_with_parent)
    assert proc.stdout is not None
    fd, pending, boot_log = proc.stdout.fileno(), b"", b""
    boot_at: float | None = None
    exit_code: int | None = None
    out = sys.stdout.buffer
    try:
        while exit_code is None:
            remaining = started + timeout - time.monotonic()
            if remaining <= 0:
                proc.kill()
                out.write(pending)
                log(f"timed out after {timeout:g} s; killed QEMU (pid {proc.pid})")
                return EXIT_TIMEOUT
            if not select.select([fd], [], [], min(remaining, 1.0))[0]:
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            pending += chunk
            while b"\n" in pending and exit_code is None:
                line, pending = pending.split(b"\n", 1)
                line = line.removesuffix(b"\r") + b"\n"
                if boot_at is None:
                    match = START_RE.search(line)
                    if match and match.group(1).decode() == nonce:
                        boot_at = time.monotonic()
                        continue
                    boot_log += line
                    if verbose:
                        sys.stderr.buffer.write(line)
                        sys.stderr.flush()
                match = EXIT_RE.search(line)
                if match and match.group(1).decode() == nonce:
                    exit_code = int(match.group(2))
                    line = line[: match.start()]
                if boot_at is not None:
                    out.write(line)
            if boot_at is not None and pending and b"@" not in pending and not pending.endswith(b"\r"):
                out.write(pending)
                pending = b""
            out.flush()
    finally:
        if proc.poll() is None:
            try:
                proc.wait(timeout=10 if exit_code is not None else 0)
            except subprocess.TimeoutExpired:
                proc.kill()
        proc.wait()
        proc.stdout.close()
    ended = time.monotonic()
    if exit_code is None or boot_at is None:
        if not verbose:
            sys.stderr.buffer.write(boot_log + pending)
        what = "the set-up in the VM failed" if exit_code is not None else "no exit marker"
        log(f"{what}; QEMU exited with {proc.returncode}; --verbose shows the kernel log")
        return EXIT_VM_FAILED
    log(f"booted, vcan0 up, in {boot_at - started:.1f} s; command exited {exit_code} after {ended - boot_at:.1f} s")
    return exit_code


def parse_args(argv: list[str]) -> argparse.Namespace:
    """Parse the command line; COMMAND follows ``--``."""
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--timeout", type=float, default=900, help="seconds (default 900)")
    parser.add_argument("--mem", type=int, default=2048, help="guest memory in MB")
    parser.add_argument("--cpus", type=int, default=2, help="guest CPUs")
    parser.add_argument(
        "--env", action="append", default=[], metavar="KEY=VALUE", help="set a variable for COMMAND (repeatable)"
    )
    parser.add_argument("--cwd", default=os.getcwd(), help="working directory (default: .)")
    parser.add_argument(
        "--results", help="writable host dir shared at the same path (default: a fresh temporary directory)"
    )
    parser.add_argument("--verbose", "-v", action="store_true", help="show the kernel log")
    parser.add_argument("--check", action="store_true", help="only check the prerequisites")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND [ARGS...]")
    args = parser.parse_args(argv)
    if args.command[:1] == ["--"]:
        args.command = args.command[1:]
    if not args.check and not args.command:
        parser.error("no COMMAND given (put it after --)")
    for item in args.env:
        if "=" not in item or not item.split("=", 1)[0]:
            parser.error(f"--env wants KEY=VALUE, not {item!r}")
    return args


def main(argv: list[str] | None = None) -> int:
    """Entry point: check, build, boot, run and report."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    found, problems, packages = find_prerequisites()
    if args.check:
        for key, value in found.items():
            print(f"ok: {key}: {value}")
        if not shutil.which("candump"):
            print("note: candump/cansend not found (optional: Debian package can-utils)")
    if problems:
        for problem in problems:
            print(f"missing: {problem}", file=sys.stderr)
        log(f"cannot start the CAN VM; install: apt-get install -y {' '.join(packages)}")
        return EXIT_MISSING
    if args.check:
        return 0
    cwd = os.path.abspath(args.cwd)
    if not os.path.isdir(cwd):
        log(f"working directory {cwd} does not exist")
        return 2
    own_results = args.results is None
    results = tempfile.mkdtemp(prefix="can-vm-results-") if own_results else args.results
    os.makedirs(results, exist_ok=True)
    results = os.path.realpath(results)
    env = {k: os.environ[k] for k in PASSED_ENV if k in os.environ}
    env.update(
        HOME="/root",
        TERM=os.environ.get("TERM", "dumb") if sys.stdout.isatty() else "dumb",
        PENDULUM_HIL_IN_VM="1",
        PENDULUM_HIL_RESULTS=results,
    )
    env.update(item.split("=", 1) for item in args.env)
    nonce = secrets.token_hex(8)
    signal.signal(signal.SIGTERM, raise_interrupt)
    signal.signal(signal.SIGINT, raise_interrupt)
    runs = cache_root() / "runs"
    for stale in runs.glob("*"):  # left behind by a killed run
        with contextlib.suppress(OSError):
            if time.time() - stale.stat().st_mtime > 86400:
                shutil.rmtree(stale, ignore_errors=True)
    run_dir = runs / nonce
    try:
        kernel, initrd = prepare_boot_files(found)
        run_dir.mkdir(parents=True)
        if re.search(r"\s", str(run_dir)):
            log(f"the cache path {run_dir} must not contain white space")
            return EXIT_VM_FAILED
        write_run_files(run_dir, args.command, cwd, results, env, nonce)
        argv = qemu_command(found, kernel, initrd, run_dir, results, args.mem, args.cpus, args.verbose)
        return run_vm(argv, nonce, args.timeout, args.verbose)
    except (OSError, LookupError, subprocess.CalledProcessError) as err:
        log(f"cannot prepare the VM: {err}")
        return EXIT_VM_FAILED
    except KeyboardInterrupt as interrupt:
        log("interrupted; QEMU killed")
        return 143 if interrupt.args == (signal.SIGTERM,) else 130
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
        if own_results:
            if os.listdir(results):
                log(f"results in {results}")
            else:
                os.rmdir(results)


if __name__ == "__main__":
    sys.exit(main())
