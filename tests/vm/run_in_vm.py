#!/usr/bin/env python3
"""Run one command inside a throw-away QEMU VM that has a real SocketCAN ``vcan0``.

The host kernel here has no AF_CAN, so tests that need vcan0 run in a VM with a stock Debian kernel
(software emulation, TCG: /dev/kvm on this machine is PVM and a stock kernel hangs under it)::

    python tests/vm/run_in_vm.py -- .venv/bin/python -m pytest -m socketcan
    python tests/vm/run_in_vm.py --check        # can a VM start here? (exit 0 yes, 77 no, else broken)

The guest sees the host's ``/`` read-only over 9p with a tmpfs overlay on top (so the host's Python and
the project's venv work unchanged), the project folder read-write over a second 9p share, and the run
folder (the guest's script, its output and exit status) over a third. It loads ``vcan``, creates
``vcan0`` (txqueuelen 1000) and runs the command from the project folder as PID 1 after ``switch_root``;
this script streams the command's output, and exits with its status. The guest has no network but
``lo`` and ``vcan0``.

Cached under ``--cache-dir`` (default ``$WMR_HIL_VM_CACHE`` or ``~/.cache/wmr-hil-vm``): the unpacked
``linux-image-<version>-amd64`` package (``apt-get download`` + ``dpkg-deb -x`` + ``depmod``) and a
busybox initramfs with the 9p/virtio/overlay modules. Host tools: qemu-system-x86_64, busybox (static),
apt-get and dpkg-deb (first run only), depmod and modprobe (kmod). See tests/vm/README.md.
"""

from __future__ import annotations

import argparse
import gzip
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROJECT_DIR = Path(__file__).resolve().parents[2]
CANNOT_START = 77  # exit status when a VM cannot start on this machine (automake's "skipped")
SETUP_FAILED = 125  # guest-side failure before the command ran (no vcan0, bad project dir)
INITRAMFS_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "overlay")
ENV_PASSED = ("PATH", "HOME", "LANG", "LC_ALL", "CI", "PYTEST_ADDOPTS", "WMR_HIL_LOG")
HOST_TOOLS = {
    "qemu-system-x86_64": "qemu-system-x86",
    "busybox": "busybox-static",
    "depmod": "kmod",
    "modprobe": "kmod",
}

# Stage 1, PID 1 of the initramfs: mount everything, then hand over to the run folder's stage2.sh.
INIT_SCRIPT = r"""#!/bin/sh
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
die() { echo "wmr-hil-vm init: $*"; echo o > /proc/sysrq-trigger; sleep 30; }
for m in $(cat /modules.list); do insmod "/modules/$m" || echo "wmr-hil-vm init: insmod $m failed"; done
opts=trans=virtio,version=9p2000.L,msize=512000
mkdir -p /share /lower /upper /newroot
mount -t 9p -o $opts,cache=none wmrrun /share || die "cannot mount the run folder"
. /share/vm.env
mount -t 9p -o $opts,cache=loose,ro hostroot /lower || die "cannot mount the host's /"
mount -t tmpfs -o mode=0755 tmpfs /upper
mkdir -p /upper/data /upper/work
mount -t overlay -o lowerdir=/lower,upperdir=/upper/data,workdir=/upper/work overlay /newroot \
    || die "cannot mount the overlay"
mkdir -p "/newroot/lib/modules/$KVER"
mount -o bind "/newroot$MODULES_DIR" "/newroot/lib/modules/$KVER" || die "cannot bind the modules"
# The fresh /tmp and /run first: a project (or CI clone) under /tmp is mounted on top of them, not hidden.
mount -t tmpfs -o mode=1777 tmpfs /newroot/tmp
mount -t tmpfs -o mode=0755 tmpfs /newroot/run
mkdir -p "/newroot$PROJECT_DIR" "/newroot$RUN_DIR"
mount -t 9p -o $opts,cache=none wmrproject "/newroot$PROJECT_DIR" || die "cannot mount the project"
mount --move /share "/newroot$RUN_DIR"
for d in proc sys dev; do mount --move /$d /newroot/$d; done
mkdir -p /newroot/dev/pts /newroot/dev/shm
mount -t devpts devpts /newroot/dev/pts
mount -t tmpfs -o mode=1777 tmpfs /newroot/dev/shm
exec switch_root /newroot /bin/sh "$RUN_DIR/stage2.sh"
die "switch_root failed"
"""

# Stage 2, PID 1 in the host's / (overlay): vcan0, then the command (command.sh) directly or under systemd.
STAGE2_TEMPLATE = r"""#!/bin/sh
run={run_dir}
cat /proc/uptime > "$run/booted"
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
fail() {{
    {{ cat "$run/setup.log"; echo "wmr-hil-vm: $*"; }} > "$run/output"
    echo {setup_failed} > "$run/status"
    sync
    echo o > /proc/sysrq-trigger
    sleep 30
}}
{{ modprobe vcan && modprobe can_raw && ip link add dev vcan0 type vcan && ip link set vcan0 txqueuelen 1000 \
    && ip link set vcan0 up && ip link set lo up; }} > "$run/setup.log" 2>&1 || fail "could not set up vcan0"
modprobe can_bcm 2>/dev/null
if [ {init} = systemd ]; then
    # Boot the host's systemd into a target that only runs the command (plus what sysinit.target pulls).
    units=/etc/systemd/system
    mkdir -p "$units"
    printf '%s\n' '[Unit]' 'Description=run_in_vm: the command' 'After=basic.target' \
        '[Service]' 'Type=oneshot' "ExecStart=/bin/sh $run/command.sh" 'TimeoutStartSec=infinity' \
        'StandardOutput=journal+console' > "$units/wmr-hil-vm-command.service"
    printf '%s\n' '[Unit]' 'Description=run_in_vm' 'Requires=basic.target' 'After=basic.target' \
        'Wants=wmr-hil-vm-command.service' 'AllowIsolate=yes' > "$units/wmr-hil-vm.target"
    ln -sfn "$units/wmr-hil-vm.target" "$units/default.target"
    exec /lib/systemd/systemd
fi
exec /bin/sh "$run/command.sh"
"""

# The command: from the project folder, output and exit status into the run folder, then power off.
COMMAND_TEMPLATE = r"""#!/bin/sh
{exports}
run={run_dir}
status={setup_failed}
if cd {project_dir}; then
    ( {command} ) > "$run/output" 2>&1 < /dev/null
    status=$?
else
    echo "wmr-hil-vm: cannot cd to {project_dir}" > "$run/output"
fi
echo "$status" > "$run/status.tmp" && mv "$run/status.tmp" "$run/status"
sync
echo o > /proc/sysrq-trigger
sleep 30
"""


class CannotStartError(RuntimeError):
    """A VM cannot start on this machine (a tool or the kernel package is missing), as opposed to a bug."""


def log(message: str) -> None:
    print(f"run_in_vm: {message}", file=sys.stderr, flush=True)


def default_cache_dir() -> Path:
    return Path(os.environ.get("WMR_HIL_VM_CACHE") or Path.home() / ".cache" / "wmr-hil-vm")


def check_host_tools() -> None:
    missing = [f"{tool} (Debian package {pkg})" for tool, pkg in HOST_TOOLS.items() if shutil.which(tool) is None]
    if missing:
        raise CannotStartError("missing " + ", ".join(missing))


def resolve_kernel_package(cache: Path) -> tuple[str, str]:
    """The versioned kernel package behind ``linux-image-amd64`` and its version, e.g. 6.1.0-58-amd64.

    Falls back to a kernel already in the cache when apt cannot tell (no package lists, offline).
    """
    try:
        out = subprocess.run(
            ["apt-cache", "depends", "linux-image-amd64"], capture_output=True, text=True, check=True
        ).stdout
        for line in out.splitlines():
            name = line.split(":", 1)[-1].strip()
            if line.strip().startswith("Depends:") and name.startswith("linux-image-"):
                return name, name.removeprefix("linux-image-")
    except (OSError, subprocess.CalledProcessError):
        pass
    cached = sorted(p.parent.name for p in cache.glob("kernel-*/.complete"))
    if cached:
        version = cached[-1].removeprefix("kernel-")
        return f"linux-image-{version}", version
    raise CannotStartError("apt does not know linux-image-amd64 (run apt-get update) and no kernel is cached")


def prepare_kernel(cache: Path, package: str, version: str) -> Path:
    """Unpack the kernel package into ``cache/kernel-VERSION`` once; returns that folder."""
    root = cache / f"kernel-{version}"
    if (root / ".complete").exists():
        return root
    if shutil.which("apt-get") is None or shutil.which("dpkg-deb") is None:
        raise CannotStartError("apt-get and dpkg-deb are needed to fetch the kernel the first time")
    log(f"fetching {package} into {root} (once)")
    shutil.rmtree(root, ignore_errors=True)
    with tempfile.TemporaryDirectory(dir=cache) as download:
        # Downloading as root into a folder the _apt user cannot write draws a harmless warning.
        fetched = subprocess.run(["apt-get", "download", "-q", package], cwd=download, capture_output=True, text=True)
        debs = list(Path(download).glob("*.deb"))
        if fetched.returncode != 0 or not debs:
            raise CannotStartError(f"apt-get download {package} failed: {fetched.stderr.strip()}")
        subprocess.run(["dpkg-deb", "-x", str(debs[0]), str(root)], check=True)
    subprocess.run(["depmod", "-b", str(root), version], check=True)
    if not (root / "boot" / f"vmlinuz-{version}").exists():
        raise RuntimeError(f"{package} has no boot/vmlinuz-{version}")
    (root / ".complete").touch()
    return root


def module_files(kernel_root: Path, version: str) -> list[Path]:
    """The .ko files for INITRAMFS_MODULES, dependencies first (built-in ones are skipped)."""
    files: list[Path] = []
    for module in INITRAMFS_MODULES:  # one per call: further arguments would be module parameters
        out = subprocess.run(
            ["modprobe", "-d", str(kernel_root), "-S", version, "--show-depends", module],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        for line in out.splitlines():
            words = line.split()
            if words[:1] == ["insmod"] and Path(words[1]) not in files:
                files.append(Path(words[1]))
    return files


def cpio_newc(entries: list[tuple[str, int, bytes]]) -> bytes:
    """A cpio archive ("newc", as the kernel reads an initramfs) of (name, mode, content) entries."""
    out = bytearray()

    def add(name: str, mode: int, data: bytes, ino: int) -> None:
        encoded = name.encode() + b"\0"
        fields = (ino, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(encoded), 0)
        out.extend(b"070701" + b"".join(b"%08X" % f for f in fields) + encoded)
        out.extend(b"\0" * (-len(out) % 4) + data)
        out.extend(b"\0" * (-len(out) % 4))

    for ino, (name, mode, data) in enumerate(entries, start=1):
        add(name, mode, data, ino)
    add("TRAILER!!!", 0, b"", 0)
    return bytes(out)


def build_initramfs(kernel_root: Path, version: str) -> Path:
    """busybox + the 9p/virtio/overlay modules + the stage-1 init, once per kernel and init script."""
    path = kernel_root / "initramfs.cpio.gz"
    stamp = kernel_root / "initramfs.stamp"  # what it was built from: rebuilt when that changes
    modules = module_files(kernel_root, version)
    recipe = INIT_SCRIPT + "".join(f"{ko}\n" for ko in modules)
    if path.exists() and stamp.exists() and stamp.read_text() == recipe:
        return path
    busybox = Path(shutil.which("busybox") or "")
    directory, file, exe, link = 0o040755, 0o100644, 0o100755, 0o120777
    entries: list[tuple[str, int, bytes]] = [(d, directory, b"") for d in ("bin", "dev", "proc", "sys", "modules")]
    entries.append(("bin/busybox", exe, busybox.read_bytes()))
    applets = subprocess.run([str(busybox), "--list"], capture_output=True, text=True, check=True).stdout.split()
    entries += [(f"bin/{applet}", link, b"busybox") for applet in applets if applet != "busybox"]
    entries += [(f"modules/{ko.name}", file, ko.read_bytes()) for ko in modules]
    entries.append(("modules.list", file, "".join(f"{ko.name}\n" for ko in modules).encode()))
    entries.append(("init", exe, INIT_SCRIPT.encode()))
    path.write_bytes(gzip.compress(cpio_newc(entries), compresslevel=1))
    stamp.write_text(recipe)
    return path


def prepare(cache: Path) -> tuple[Path, Path, str]:
    """(vmlinuz, initramfs, kernel version), fetching and building what the cache lacks."""
    check_host_tools()
    cache.mkdir(parents=True, exist_ok=True)
    package, version = resolve_kernel_package(cache)
    kernel_root = prepare_kernel(cache, package, version)
    return kernel_root / "boot" / f"vmlinuz-{version}", build_initramfs(kernel_root, version), version


def qemu_command(vmlinuz: Path, initramfs: Path, run_dir: Path, project: Path, memory_mb: int, cpus: int) -> list[str]:
    def share(tag: str, path: Path, readonly: bool) -> list[str]:
        ro = ",readonly=on" if readonly else ""
        return [
            "-fsdev",
            f"local,id={tag},path={path},security_model=none,multidevs=remap{ro}",
            "-device",
            f"virtio-9p-pci,fsdev={tag},mount_tag={tag}",
        ]

    return [
        "qemu-system-x86_64",
        *("-M", "pc,accel=tcg", "-cpu", "max", "-smp", str(cpus), "-m", str(memory_mb)),
        *("-nodefaults", "-no-user-config", "-display", "none", "-vga", "none", "-nic", "none", "-no-reboot"),
        *("-chardev", f"file,id=console,path={run_dir / 'console.log'}", "-serial", "chardev:console"),
        *share("hostroot", Path("/"), readonly=True),
        *share("wmrproject", project, readonly=False),
        *share("wmrrun", run_dir, readonly=False),
        *("-kernel", str(vmlinuz), "-initrd", str(initramfs)),
        *("-append", "console=ttyS0 quiet panic=-1 rdinit=/init"),
    ]


def write_run_files(
    run_dir: Path, project: Path, kernel_root: Path, version: str, command: list[str], init: str
) -> None:
    for path in (run_dir, project, kernel_root):
        if any(c.isspace() or c in "'\"\\$`" for c in str(path)):
            raise CannotStartError(f"path {path} has characters the guest's shell scripts do not quote")
    (run_dir / "vm.env").write_text(
        f"RUN_DIR={run_dir}\nPROJECT_DIR={project}\nKVER={version}\n"
        f"MODULES_DIR={kernel_root / 'lib' / 'modules' / version}\n"
    )
    env = {k: os.environ[k] for k in ENV_PASSED if k in os.environ}
    env.update({"TERM": "dumb", "PYTHONUNBUFFERED": "1", "WMR_HIL_IN_VM": init})
    fields = {
        "exports": "\n".join(f"export {k}={shlex.quote(v)}" for k, v in env.items()),
        "run_dir": shlex.quote(str(run_dir)),
        "project_dir": shlex.quote(str(project)),
        "command": shlex.join(command),
        "setup_failed": SETUP_FAILED,
        "init": init,
    }
    (run_dir / "stage2.sh").write_text(STAGE2_TEMPLATE.format(**fields))
    (run_dir / "command.sh").write_text(COMMAND_TEMPLATE.format(**fields))


def boot_and_run(
    command: list[str], cache: Path, project: Path, timeout_s: float, memory_mb: int, cpus: int, init: str = "sh"
) -> int:
    vmlinuz, initramfs, version = prepare(cache)
    (cache / "runs").mkdir(exist_ok=True)
    run_dir = Path(tempfile.mkdtemp(prefix="run-", dir=cache / "runs"))
    try:
        write_run_files(run_dir, project, vmlinuz.parents[1], version, command, init)
        qemu = qemu_command(vmlinuz, initramfs, run_dir, project, memory_mb, cpus)
        return _supervise(qemu, run_dir, timeout_s)
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def _supervise(qemu: list[str], run_dir: Path, timeout_s: float) -> int:
    """Start qemu, stream the guest command's output, enforce the timeout, return the guest's status."""
    start = time.monotonic()
    booted_at = None
    offset = 0
    output = run_dir / "output"
    with (run_dir / "qemu.log").open("wb") as qemu_log:
        proc = subprocess.Popen(qemu, stdin=subprocess.DEVNULL, stdout=qemu_log, stderr=qemu_log)
        try:
            while True:
                finished = proc.poll() is not None
                if booted_at is None and (run_dir / "booted").exists():
                    booted_at = time.monotonic()
                if output.exists():
                    with output.open("rb") as f:
                        f.seek(offset)
                        chunk = f.read()
                    offset += len(chunk)
                    sys.stdout.buffer.write(chunk)
                    sys.stdout.flush()
                if finished:
                    break
                if time.monotonic() - start > timeout_s:
                    log(f"timed out after {timeout_s:.0f} s: killing qemu")
                    proc.kill()
                    proc.wait()
                    _show_console(run_dir)
                    return 124
                time.sleep(0.2)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    total = time.monotonic() - start
    status_file = run_dir / "status"
    if not status_file.exists():
        log(f"the guest ended without an exit status (qemu exit {proc.returncode}) after {total:.1f} s")
        _show_console(run_dir)
        return SETUP_FAILED
    status = int(status_file.read_text().strip() or SETUP_FAILED)
    boot = (booted_at or start) - start
    guest_uptime = (run_dir / "booted").read_text().split()[0] if (run_dir / "booted").exists() else "?"
    log(
        f"boot {boot:.1f} s (guest uptime {guest_uptime} s at the command), "
        f"command + power-off {total - boot:.1f} s, total {total:.1f} s, exit status {status}"
    )
    return status


def _show_console(run_dir: Path) -> None:
    for name in ("console.log", "qemu.log"):
        path = run_dir / name
        if path.exists() and path.stat().st_size:
            log(f"--- {name} (last 40 lines) ---")
            lines = path.read_text(errors="replace").splitlines()[-40:]
            print("\n".join(lines), file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="see tests/vm/README.md")
    parser.add_argument("--check", action="store_true", help="boot once with `true`: exit 0 ok, 77 cannot start")
    parser.add_argument("--cache-dir", type=Path, default=default_cache_dir(), help="kernel and initramfs cache")
    parser.add_argument("--project", type=Path, default=PROJECT_DIR, help="folder shared read-write, the cwd")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds before the VM is killed (exit 124)")
    parser.add_argument("--memory", type=int, default=1024, help="guest RAM in MiB")
    parser.add_argument("--cpus", type=int, default=2)
    parser.add_argument(
        "--systemd",
        action="store_true",
        help="boot the host's systemd as PID 1 and run the command as a service (for testing units)",
    )
    parser.add_argument("command", nargs="*", help="after --: the command to run inside the VM")
    args = parser.parse_args(argv)
    if args.check == bool(args.command):
        parser.error("give either --check or -- COMMAND...")
    command = ["true"] if args.check else args.command
    try:
        status = boot_and_run(
            command,
            args.cache_dir.resolve(),
            args.project.resolve(),
            args.timeout,
            args.memory,
            args.cpus,
            "systemd" if args.systemd else "sh",
        )
    except CannotStartError as err:
        print(f"run_in_vm: cannot start a VM here: {err}", file=sys.stderr)
        return CANNOT_START
    if args.check:
        print("run_in_vm: a VM can start here" if status == 0 else f"run_in_vm: the VM is broken (status {status})")
    return status


if __name__ == "__main__":
    sys.exit(main())
