"""Helpers of the deploy/ tests: the units, and deploy/install.sh run into a temporary root."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

PROJECT = Path(__file__).resolve().parents[2]
DEPLOY = PROJECT / "deploy"
HOST_UNITS = Path("/usr/lib/systemd/system")  # multi-user.target, sysinit.target... for verify --root

#: units as enabled on a robot (can0) and on the bench (vcan0)
SERVICES = (
    "wmr-hil-router.service",
    "wmr-hil-camera.service",
    "wmr-hil-servo.service",
    "wmr-hil-base@can0.service",
    "wmr-hil-base@vcan0.service",
    "wmr-hil-sim-base@vcan0.service",
    "wmr-hil-robot@can0.service",
    "wmr-hil-view.service",
)
UNITS = ("wmr-hil.target", *SERVICES)
UNIT_FILES = (
    "wmr-hil.target",
    "wmr-hil-router.service",
    "wmr-hil-camera.service",
    "wmr-hil-servo.service",
    "wmr-hil-base@.service",
    "wmr-hil-sim-base@.service",
    "wmr-hil-robot@.service",
    "wmr-hil-view.service",
)


def systemd_analyze() -> str:
    path = shutil.which("systemd-analyze")
    if path is None:
        pytest.skip("systemd-analyze is missing (Debian package systemd)")
    return path


def fake_tools(bin_dir: Path, log: Path) -> dict[str, str]:
    """An environment whose systemctl, udevadm and networkctl only record that they were called, and fail."""
    bin_dir.mkdir(parents=True, exist_ok=True)
    for tool in ("systemctl", "udevadm", "networkctl"):
        script = bin_dir / tool
        script.write_text(f'#!/bin/sh\necho "{tool} $*" >> "{log}"\nexit 1\n')
        script.chmod(script.stat().st_mode | stat.S_IEXEC)
    return {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}"}


def install(root: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """deploy/install.sh --root ROOT --no-venv ARGS (no venv: that would need PyPI)."""
    return subprocess.run(
        ["bash", str(DEPLOY / "install.sh"), "--root", str(root), "--no-venv", *args],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )


def stub_executable(root: Path, prefix: str = "/opt/wmr-hil") -> Path:
    """What the venv's console script would be: verify insists that ExecStart= is executable."""
    exe = root / prefix.lstrip("/") / "venv" / "bin" / "wmr-hil"
    exe.parent.mkdir(parents=True, exist_ok=True)
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    return exe
