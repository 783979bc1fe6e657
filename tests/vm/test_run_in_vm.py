"""The host-side parts of run_in_vm.py that need no VM: the initramfs archive and the guest's scripts."""

from __future__ import annotations

import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import run_in_vm


def test_cpio_newc_is_read_back_by_cpio(tmp_path: Path) -> None:
    if shutil.which("cpio") is None:
        pytest.skip("cpio is missing (Debian package cpio)")
    archive = run_in_vm.cpio_newc(
        [
            ("bin", 0o040755, b""),
            ("bin/busybox", 0o100755, b"\x7fELF" + bytes(range(256)) * 3),
            ("bin/sh", 0o120777, b"busybox"),
            ("init", 0o100755, b"#!/bin/sh\necho odd length\n"),
        ]
    )
    out = tmp_path / "out"
    out.mkdir()
    subprocess.run(["cpio", "-idm", "--quiet"], input=archive, cwd=out, check=True)
    assert (out / "bin/busybox").read_bytes() == b"\x7fELF" + bytes(range(256)) * 3
    assert (out / "bin/sh").is_symlink() and str((out / "bin/sh").readlink()) == "busybox"
    assert (out / "init").read_text() == "#!/bin/sh\necho odd length\n"
    assert (out / "init").stat().st_mode & 0o111


def test_run_files_quote_the_command(tmp_path: Path) -> None:
    project = tmp_path / "project"
    project.mkdir()
    command = [".venv/bin/python", "-c", "print('it''s $HOME; `x`')"]
    run_in_vm.write_run_files(tmp_path, project, tmp_path / "kernel", "6.1.0-0-amd64", command, "sh")
    script = (tmp_path / "command.sh").read_text()  # never run it here: it ends by powering the machine off
    line = next(li for li in script.splitlines() if li.strip().startswith("( "))
    assert shlex.split(line.strip()[2 : line.strip().index(" )")]) == command
    assert "MODULES_DIR=" in (tmp_path / "vm.env").read_text()


def test_paths_the_guest_cannot_quote_are_refused(tmp_path: Path) -> None:
    spaced = tmp_path / "my project"
    spaced.mkdir()
    with pytest.raises(run_in_vm.CannotStartError):
        run_in_vm.write_run_files(tmp_path, spaced, tmp_path, "6.1.0-0-amd64", ["true"], "sh")
