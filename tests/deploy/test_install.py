"""deploy/install.sh and deploy/uninstall.sh, into temporary roots: what they write, and that they are idempotent."""

from __future__ import annotations

import subprocess
from pathlib import Path

from deploy_helpers import DEPLOY, UNIT_FILES, fake_tools, install


def tree(root: Path) -> dict[str, str]:
    """Every file and symlink under ``root`` -> its content or link target (directories left out)."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            out[rel] = "-> " + str(path.readlink())
        elif path.is_file():
            out[rel] = path.read_text(errors="replace")
    return out


def test_dry_run_prints_the_plan_and_changes_nothing(tmp_path: Path) -> None:
    root = tmp_path / "root"
    root.mkdir()
    done = install(root, "--dry-run")
    assert done.returncode == 0, done.stderr
    assert tree(root) == {}
    for unit in UNIT_FILES:
        assert f"{root}/etc/systemd/system/{unit}" in done.stdout
    assert "/etc/wmr-hil/wmr-hil.toml" in done.stdout
    assert f"ln -sfn /etc/systemd/system/wmr-hil.target {root}/etc/systemd/system/multi-user.target.wants/" in (
        done.stdout
    )


def test_dry_run_on_the_live_system_shows_systemctl_and_the_venv(tmp_path: Path) -> None:
    log = tmp_path / "calls"
    env = fake_tools(tmp_path / "bin", log)
    done = subprocess.run(
        ["bash", str(DEPLOY / "install.sh"), "--dry-run"], capture_output=True, text=True, env=env, check=False
    )
    assert done.returncode == 0, done.stderr
    assert "+ python3 -m venv /opt/wmr-hil/venv" in done.stdout
    assert "+ systemctl enable wmr-hil.target wmr-hil-router.service wmr-hil-camera.service" in done.stdout
    assert "wmr-hil-base@can0.service" in done.stdout
    assert not log.exists()  # printed, not called


def test_install_into_a_root_without_systemctl(tmp_path: Path) -> None:
    root = tmp_path / "root"
    log = tmp_path / "calls"
    done = install(root, "--prefix", "/srv/wmr", env=fake_tools(tmp_path / "bin", log))
    assert done.returncode == 0, done.stderr
    assert not log.exists(), log.read_text()  # no systemctl, udevadm or networkctl with --root

    units = root / "etc/systemd/system"
    for unit in UNIT_FILES:
        assert (units / unit).is_file(), unit
    router = (units / "wmr-hil-router.service").read_text()
    assert "ExecStart=/srv/wmr/venv/bin/wmr-hil router --config /etc/wmr-hil/wmr-hil.toml" in router
    assert "/opt/wmr-hil" not in router

    wants = {p.name: str(p.readlink()) for p in (units / "wmr-hil.target.wants").iterdir()}
    assert wants == {
        "wmr-hil-router.service": "/etc/systemd/system/wmr-hil-router.service",
        "wmr-hil-camera.service": "/etc/systemd/system/wmr-hil-camera.service",
        "wmr-hil-servo.service": "/etc/systemd/system/wmr-hil-servo.service",
        "wmr-hil-base@can0.service": "/etc/systemd/system/wmr-hil-base@.service",
    }
    assert (units / "multi-user.target.wants/wmr-hil.target").readlink() == Path("/etc/systemd/system/wmr-hil.target")

    network = root / "etc/systemd/network"
    assert sorted(p.name for p in network.iterdir()) == ["80-can.link", "80-can0.network"]
    config = root / "etc/wmr-hil/wmr-hil.toml"
    assert config.read_text() == (DEPLOY / "wmr-hil.toml").read_text()
    assert (root / "etc/sysusers.d/wmr-hil.conf").is_file()
    assert (root / "srv/wmr/share/deploy/uninstall.sh").stat().st_mode & 0o111


def test_install_twice_is_a_no_op_and_keeps_the_operators_config(tmp_path: Path) -> None:
    root = tmp_path / "root"
    assert install(root).returncode == 0
    config = root / "etc/wmr-hil/wmr-hil.toml"
    config.write_text(config.read_text().replace('name = "wmr1"', 'name = "rover7"'))
    before = tree(root)
    again = install(root)
    assert again.returncode == 0, again.stderr
    assert "keeping the existing" in again.stdout
    assert tree(root) == before


def test_bench_install_uses_vcan0(tmp_path: Path) -> None:
    root = tmp_path / "root"
    assert install(root, "--bench").returncode == 0
    wants = sorted(p.name for p in (root / "etc/systemd/system/wmr-hil.target.wants").iterdir())
    assert "wmr-hil-base@vcan0.service" in wants
    assert "wmr-hil-sim-base@vcan0.service" in wants
    assert "wmr-hil-base@can0.service" not in wants
    assert sorted(p.name for p in (root / "etc/systemd/network").iterdir()) == [
        "80-can.link",
        "80-vcan0.netdev",
        "80-vcan0.network",
    ]
    assert 'can = "socketcan:vcan0"' in (root / "etc/wmr-hil/wmr-hil.toml").read_text().split("[sim_base]")[0]


def test_switching_to_the_bench_disables_the_can0_base(tmp_path: Path) -> None:
    root = tmp_path / "root"
    assert install(root).returncode == 0
    assert install(root, "--bench").returncode == 0
    wants = sorted(p.name for p in (root / "etc/systemd/system/wmr-hil.target.wants").iterdir())
    assert [w for w in wants if "base@" in w] == ["wmr-hil-base@vcan0.service", "wmr-hil-sim-base@vcan0.service"]


def test_composed_install_enables_the_robot_instead_of_its_parts_and_back(tmp_path: Path) -> None:
    root = tmp_path / "root"
    wants_dir = root / "etc/systemd/system/wmr-hil.target.wants"
    assert install(root).returncode == 0
    assert install(root, "--composed").returncode == 0
    assert sorted(p.name for p in wants_dir.iterdir()) == ["wmr-hil-robot@can0.service", "wmr-hil-router.service"]
    assert (wants_dir / "wmr-hil-robot@can0.service").readlink() == Path("/etc/systemd/system/wmr-hil-robot@.service")
    assert install(root).returncode == 0
    assert sorted(p.name for p in wants_dir.iterdir()) == [
        "wmr-hil-base@can0.service",
        "wmr-hil-camera.service",
        "wmr-hil-router.service",
        "wmr-hil-servo.service",
    ]


def test_uninstall_removes_what_install_wrote(tmp_path: Path) -> None:
    root = tmp_path / "root"
    (root / "var/lib/wmr-hil").mkdir(parents=True)
    (root / "var/lib/wmr-hil/teach.json").write_text("{}")
    empty = tree(root)
    assert install(root).returncode == 0
    assert install(root, "--bench").returncode == 0
    (root / "var/cache/wmr-hil/numba").mkdir(parents=True)  # what the units' CacheDirectory= gathered
    (root / "var/cache/wmr-hil/numba/dots_kernel.nbi").write_text("")
    sysusers = {k: v for k, v in tree(root).items() if k.startswith("etc/") and Path(k).name in _USER_DB}

    uninstall = ["bash", str(DEPLOY / "uninstall.sh"), "--root", str(root)]
    done = subprocess.run(uninstall, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    left = tree(root)
    assert set(left) == set(empty) | set(sysusers) | {"etc/wmr-hil/wmr-hil.toml", "etc/wmr-hil/wmr-hil.toml.default"}

    purge = subprocess.run([*uninstall, "--purge"], capture_output=True, text=True, check=False)
    assert purge.returncode == 0, purge.stderr
    assert set(tree(root)) == set(sysusers)  # the user stays: files may still belong to it
    again = subprocess.run([*uninstall, "--purge"], capture_output=True, text=True, check=False)
    assert again.returncode == 0, again.stderr


_USER_DB = {"passwd", "group", "shadow", "gshadow", ".pwd.lock"}
