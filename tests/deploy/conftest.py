"""Fixtures for the deploy/ tests: the install script run into a temporary root."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from deploy_helpers import HOST_UNITS, install, stub_executable


@pytest.fixture(scope="session")
def installed_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A root with the robot install (can0) and then the bench one (vcan0) on top, as systemd would see it.

    The host's /usr/lib/systemd/system is copied in, so that ``systemd-analyze verify --root`` finds
    multi-user.target and friends; the venv is a stub (see ``stub_executable``).
    """
    root = tmp_path_factory.mktemp("root")
    if HOST_UNITS.is_dir():
        shutil.copytree(HOST_UNITS, root / HOST_UNITS.relative_to("/"), symlinks=True)
    for args in ((), ("--bench",)):
        done = install(root, *args)
        assert done.returncode == 0, done.stderr
    # The bench run disables base@can0 (one base per robot); enable it again by hand for the checks.
    wants = root / "etc/systemd/system/wmr-hil.target.wants"
    (wants / "wmr-hil-base@can0.service").symlink_to("/etc/systemd/system/wmr-hil-base@.service")
    stub_executable(root)
    return root
