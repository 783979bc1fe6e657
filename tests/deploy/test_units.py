"""The systemd units, networkd files and default config in deploy/: valid, hardened, consistent."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from deploy_helpers import DEPLOY, SERVICES, UNIT_FILES, UNITS, systemd_analyze

from wmr_hil.cli import VERBS

MAX_EXPOSURE = 2.5
EXEC_START = re.compile(r"^/opt/wmr-hil/venv/bin/wmr-hil (?P<verb>[a-z-]+) --config /etc/wmr-hil/wmr-hil\.toml$")


def parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """Sections of a systemd-style INI file -> (key, value) in order; keys may repeat, as in systemd."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), [])
            continue
        key, _, value = line.partition("=")
        assert current is not None, f"{path}: {line!r} before any section"
        current.append((key.strip(), value.strip()))
    return sections


def values(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def one(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> str:
    found = values(unit, section, key)
    assert len(found) == 1, f"[{section}] {key}= given {len(found)} times"
    return found[0]


@pytest.mark.parametrize("unit", UNITS)
def test_systemd_analyze_verify_says_nothing(unit: str, installed_root: Path) -> None:
    """verify exits 0 on unknown keys and typos ("Unknown key 'Restrat'"), so any output at all fails."""
    done = subprocess.run(
        [systemd_analyze(), "verify", f"--root={installed_root}", "--man=no", unit],
        capture_output=True,
        text=True,
        check=False,
    )
    assert (done.returncode, done.stdout, done.stderr) == (0, "", "")


@pytest.mark.parametrize("unit", SERVICES)
def test_security_exposure_at_most_2_5(unit: str, installed_root: Path) -> None:
    done = subprocess.run(
        [systemd_analyze(), "security", "--offline=yes", f"--root={installed_root}", "--no-pager", unit],
        capture_output=True,
        text=True,
        check=False,
    )
    found = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", done.stdout)
    assert found, done.stdout + done.stderr
    exposure = float(found.group(1))
    print(f"{unit}: exposure {exposure}")
    assert exposure <= MAX_EXPOSURE, done.stdout


@pytest.mark.parametrize("name", [u for u in UNIT_FILES if u.endswith(".service")])
def test_service_contract(name: str) -> None:
    unit = parse_unit(DEPLOY / name)
    service = "Service"
    verb = EXEC_START.match(one(unit, service, "ExecStart"))
    assert verb, one(unit, service, "ExecStart")
    assert verb["verb"] in VERBS
    assert one(unit, service, "Type") == "notify"
    assert one(unit, service, "NotifyAccess") == "main"
    assert one(unit, service, "WatchdogSec") == "2s"
    assert one(unit, service, "Restart") == "on-failure"
    assert one(unit, service, "NoNewPrivileges") == "yes"
    assert one(unit, service, "ProtectSystem") == "strict"
    assert one(unit, service, "CapabilityBoundingSet") == ""
    assert one(unit, service, "User") == "wmr-hil"
    assert one(unit, "Unit", "PartOf") == "wmr-hil.target"
    assert one(unit, "Install", "WantedBy") == "wmr-hil.target"
    families = set(one(unit, service, "RestrictAddressFamilies").split())
    speaks_can = verb["verb"] in ("base", "sim-base", "robot")
    assert families == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"} | ({"AF_CAN"} if speaks_can else set())


@pytest.mark.parametrize("name", ["wmr-hil-base@.service", "wmr-hil-sim-base@.service", "wmr-hil-robot@.service"])
def test_base_units_are_bound_to_their_can_interface(name: str) -> None:
    unit = parse_unit(DEPLOY / name)
    device = "sys-subsystem-net-devices-%i.device"
    assert values(unit, "Unit", "BindsTo") == [device]
    assert device in " ".join(values(unit, "Unit", "After")).split()


def test_clients_start_after_the_router() -> None:
    for name in UNIT_FILES:
        if name.endswith(".service") and name != "wmr-hil-router.service":
            unit = parse_unit(DEPLOY / name)
            assert "wmr-hil-router.service" in values(unit, "Unit", "Wants"), name
            assert "wmr-hil-router.service" in " ".join(values(unit, "Unit", "After")).split(), name


def test_the_composed_robot_never_runs_beside_the_parts_it_replaces() -> None:
    """Two drivers on one base would fight: the robot unit conflicts with the three it replaces."""
    unit = parse_unit(DEPLOY / "wmr-hil-robot@.service")
    conflicts = set(" ".join(values(unit, "Unit", "Conflicts")).split())
    assert conflicts == {"wmr-hil-camera.service", "wmr-hil-servo.service", "wmr-hil-base@%i.service"}
    # the camera's devices, and PM QoS ([host] cpu_dma_latency_us)
    assert values(unit, "Service", "DeviceAllow") == ["char-video4linux rw", "/dev/cpu_dma_latency w"]


@pytest.mark.parametrize("name", [n for n in UNIT_FILES if n.endswith(".service")])
def test_only_the_units_that_track_dots_may_jit_and_they_cache_what_they_compile(name: str) -> None:
    """numba's kernel (wmr_hil/vision/dots_kernel.py) needs W^X off; every other unit keeps it on.
    Where it runs, its cache lies in the unit's own CacheDirectory= (ProtectSystem=strict leaves no
    other writable place), so a restart loads the kernel instead of compiling it again."""
    unit = parse_unit(DEPLOY / name)
    verb = EXEC_START.match(one(unit, "Service", "ExecStart"))
    assert verb is not None
    tracks_dots = verb["verb"] in ("camera", "robot")
    assert one(unit, "Service", "MemoryDenyWriteExecute") == ("no" if tracks_dots else "yes")
    env = dict(item.split("=", 1) for line in values(unit, "Service", "Environment") for item in line.split())
    if tracks_dots:
        cache = one(unit, "Service", "CacheDirectory")
        assert env["NUMBA_CACHE_DIR"].startswith(f"/var/cache/{cache}/")
    else:
        assert "NUMBA_CACHE_DIR" not in env


def test_target_is_wanted_at_boot() -> None:
    assert one(parse_unit(DEPLOY / "wmr-hil.target"), "Install", "WantedBy") == "multi-user.target"


def test_can0_link_set_up() -> None:
    network = parse_unit(DEPLOY / "network/80-can0.network")
    assert one(network, "Match", "Name") == "can0"
    assert one(network, "CAN", "BitRate") == "500K"
    assert one(network, "CAN", "SamplePoint") == "87.5%"
    assert one(network, "CAN", "RestartSec") == "100ms"  # bus-off recovery
    assert one(network, "Link", "RequiredForOnline") == "no"  # else wait-online holds the boot


def test_vcan0_and_tx_queue() -> None:
    netdev = parse_unit(DEPLOY / "network/80-vcan0.netdev")
    assert (one(netdev, "NetDev", "Name"), one(netdev, "NetDev", "Kind")) == ("vcan0", "vcan")
    assert one(parse_unit(DEPLOY / "network/80-vcan0.network"), "Match", "Name") == "vcan0"
    link = parse_unit(DEPLOY / "network/80-can.link")
    assert one(link, "Match", "Type") == "can"
    assert int(one(link, "Link", "TxQueueLength")) >= 1000  # the default 10 gives python-can ENOBUFS


def test_default_config_is_accepted_by_every_process() -> None:
    """deploy/wmr-hil.toml through the same validation the processes run at start-up."""
    from wmr_hil.drivers.base_driver import BaseSettings
    from wmr_hil.drivers.camera import backend_settings, grabber_settings
    from wmr_hil.sim_backends.sim_base import SimBaseSettings

    from wmr_hil.config import RobotSettings, intrinsics_from_config, load_toml, section
    from wmr_hil.control.settings import servo_config_from_table
    from wmr_hil.nodes.servo import ServoSettings
    from wmr_hil.transport import ZenohSettings

    data = load_toml(DEPLOY / "wmr-hil.toml")
    assert section(RobotSettings, data, "robot").name == "wmr1"
    zenoh = section(ZenohSettings, data, "zenoh")
    assert all("127.0.0.1" in e for e in zenoh.connect)  # loopback only
    intrinsics_from_config(data)
    assert section(ServoSettings, data, "servo").teach_file.startswith("/var/lib/wmr-hil/")  # StateDirectory=
    servo_config_from_table(data["controller"])
    base = section(BaseSettings, data, "base")
    assert (base.can, base.cmd_timeout) == ("socketcan:can0", 0.1)
    assert section(SimBaseSettings, data, "sim_base").can == "socketcan:vcan0"
    grabber = grabber_settings(data)
    assert grabber.teach_file == section(ServoSettings, data, "servo").teach_file
    assert backend_settings(grabber, data).source == "0"  # [grabber.opencv]


def test_the_frame_loops_units_may_hold_pm_qos_and_no_other_unit_may() -> None:
    """[host] cpu_dma_latency_us is held by the camera process or the composed robot (PM QoS is one
    bound for the whole host: one holder is enough); the udev rule lets the wmr-hil group write it."""
    for other in UNIT_FILES:
        if other.endswith(".service"):
            allowed = "/dev/cpu_dma_latency w" in values(parse_unit(DEPLOY / other), "Service", "DeviceAllow")
            assert allowed == (other in ("wmr-hil-camera.service", "wmr-hil-robot@.service")), other
    rule = (DEPLOY / "udev" / "70-wmr-hil-cpu-latency.rules").read_text()
    lines = [line for line in rule.splitlines() if line and not line.startswith("#")]
    assert lines == ['KERNEL=="cpu_dma_latency", SUBSYSTEM=="misc", GROUP="wmr-hil", MODE="0660"']
    assert "udev/70-wmr-hil-cpu-latency.rules" in (DEPLOY / "install.sh").read_text()


@pytest.mark.parametrize("name", [u for u in UNIT_FILES if u.endswith(".service")])
def test_only_the_units_that_send_wheel_commands_run_real_time(name: str) -> None:
    """The driver's periodic send holds its rate with every core loaded (issue 17): SCHED_FIFO, at a
    priority below the kernel's IRQ threads (50), and the process may not raise it (RestrictRealtime)."""
    unit = parse_unit(DEPLOY / name)
    assert one(unit, "Service", "RestrictRealtime") == "yes"
    if name in ("wmr-hil-base@.service", "wmr-hil-robot@.service"):
        assert one(unit, "Service", "CPUSchedulingPolicy") == "fifo"
        assert 1 <= int(one(unit, "Service", "CPUSchedulingPriority")) < 50
    else:
        assert values(unit, "Service", "CPUSchedulingPolicy") == []
