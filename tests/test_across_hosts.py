"""Robot and station on two "hosts": Linux network namespaces joined by a veth pair.

The robot's namespace runs ``wmr-hil router`` (loopback for its own processes, TLS on the veth for
stations, the generated access control) and a stand-in for the robot's processes: a "servo" peer
putting velocity commands at 50 Hz and odometry, servo state and health, and a "base" peer
counting the commands that reach it (the servo's, and any other: a station's). The station's
namespace runs ``wmr-hil station`` and plain Zenoh clients, each with a certificate from a CA made
here (never a committed key): station1 is a commander, viewer an observer, wmr2 another robot of
the fleet, mallory holds a certificate of another CA.

Checked: the station sees the robot across the link; a commander's stop reaches the robot; an
observer's put is denied and counted by the router and nothing of it reaches the robot; another
robot reads odometry and not commands; a ROS 2 node on the station's host reads the robot's ROS
topics and drives it through the bridge only with a commander's identity; a wrong certificate is
refused; with the link down the robot's commands keep flowing on loopback and the station
reconnects when it is back. Figures
(printed, never asserted): station-to-robot one-way latency across the link (median of N puts;
both namespaces share the host's clock) and the router's CPU per denied put.

Needs root, ``ip netns`` and the ``cryptography`` package; skipped with the reason otherwise.
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import os
import shutil
import statistics
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.slow

ROBOT_IP = "10.77.31.1"
STATION_IP = "10.77.31.2"
TLS_PORT = 7448
ROBOT = "wmr1"


def _netns_available() -> str:
    """ "" when namespaces can be made here, else why not."""
    if os.geteuid() != 0:
        return "needs root for ip netns"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is missing"
    name = f"wmrprobe{os.getpid()}"
    probe = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"ip netns add failed: {probe.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return ""


_WHY_NOT = _netns_available()
if _WHY_NOT:
    print(f"test_across_hosts skipped: {_WHY_NOT}")
    pytest.skip(_WHY_NOT, allow_module_level=True)

x509 = pytest.importorskip("cryptography.x509", reason="the cryptography package makes the test certificates")
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import NameOID  # noqa: E402

# --- certificates ------------------------------------------------------------------------------------


def _name(cn: str) -> Any:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _validity(builder: Any) -> Any:
    now = datetime.datetime.now(datetime.UTC)
    return builder.not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=1))


def make_ca(folder: Path, cn: str) -> tuple[Any, Any]:
    key = ec.generate_private_key(ec.SECP256R1())
    builder = _validity(
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
    ).add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
    cert = builder.sign(key, hashes.SHA256())
    (folder / f"{cn}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return key, cert


def make_leaf(folder: Path, ca: tuple[Any, Any], cn: str, ips: tuple[str, ...] = ()) -> tuple[Path, Path]:
    """A certificate for ``cn`` signed by ``ca``, with ``ips`` as subject alternative names (a server's)."""
    ca_key, ca_cert = ca
    key = ec.generate_private_key(ec.SECP256R1())
    builder = _validity(
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
    )
    if ips:
        sans = [x509.IPAddress(ipaddress.ip_address(ip)) for ip in ips]
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    pem, private = folder / f"{cn}.pem", folder / f"{cn}.key"
    pem.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    private.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    private.chmod(0o600)
    return pem, private


# --- the two hosts -----------------------------------------------------------------------------------


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


class Hosts:
    def __init__(self) -> None:
        tag = os.getpid() % 100000
        self.robot_ns, self.station_ns = f"wmrr{tag}", f"wmrs{tag}"
        self.robot_if, self.station_if = f"wr{tag}", f"ws{tag}"

    def up(self) -> None:
        _ip("netns", "add", self.robot_ns)
        _ip("netns", "add", self.station_ns)
        _ip("link", "add", self.robot_if, "type", "veth", "peer", "name", self.station_if)
        _ip("link", "set", self.robot_if, "netns", self.robot_ns)
        _ip("link", "set", self.station_if, "netns", self.station_ns)
        _ip("-n", self.robot_ns, "addr", "add", f"{ROBOT_IP}/24", "dev", self.robot_if)
        _ip("-n", self.station_ns, "addr", "add", f"{STATION_IP}/24", "dev", self.station_if)
        for ns, dev in ((self.robot_ns, self.robot_if), (self.station_ns, self.station_if)):
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")

    def link(self, up: bool) -> None:
        _ip("-n", self.robot_ns, "link", "set", self.robot_if, "up" if up else "down")

    def down(self) -> None:
        for ns in (self.robot_ns, self.station_ns):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def run_in(ns: str, args: list[str], **kwargs: Any) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, *args], text=True, **kwargs)


class Lines:
    """A process's stdout lines, read by a thread; JSON lines parsed."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def objects(self) -> list[dict[str, Any]]:
        out = []
        for line in list(self.lines):
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
        return out

    def last(self) -> dict[str, Any]:
        objects = self.objects()
        return objects[-1] if objects else {}

    def wait(self, condition: Any, timeout: float = 15.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            last = self.last()
            if last and condition(last):
                return last
            time.sleep(0.05)
        raise AssertionError(f"not seen within {timeout} s; last: {self.last()}")


#: The robot's processes, stood in for: a servo peer and a base peer on loopback, linked through the
#: router's gossip; the base peer prints what reached it every 0.2 s.
ROBOT_STAND_IN = textwrap.dedent(
    """
    import json, sys, threading, time
    from wmr_hil import topics
    from wmr_hil.messages import Health, Odometry, ServoState, VelocityCommand
    from wmr_hil.station_stop import StationStop
    from wmr_hil.transport import ROBOT_PEER_LISTEN, ZenohSettings, open_session
    robot = sys.argv[1]
    peer = ZenohSettings(mode="peer", connect=("tcp/127.0.0.1:7447",), listen=ROBOT_PEER_LISTEN)
    servo, base = open_session(peer), open_session(peer)
    seen = {"servo_cmds": 0, "foreign_cmds": 0, "arbiter_cmds": 0, "modes": [], "pings": [], "router_rejected": None,
            "bridge_level": None, "held": False, "zeroed": 0}
    lock = threading.Lock()
    class LatchNode:  # what the motor driver's stop latch uses of its Node, on the base peer's session
        def __init__(self):
            self.robot, self.subs = robot, []
        def publisher(self, key, **_):
            return base.declare_publisher(key)
        def subscribe(self, key, callback):
            self.subs.append(base.declare_subscriber(key, callback))
    class NoMotor:
        def command(self, v, w, **_):
            return 0
    latch = StationStop(LatchNode(), NoMotor(), recall=False)  # the driver's latch, as wmr-hil base holds it
    def on_cmd(sample):
        cmd = VelocityCommand.decode(sample.payload.to_bytes())
        # the servo answers frames (frame_seq > 0); the ROS 2 bridge's arbiter does not; a station counts from 0
        kind = "servo_cmds" if cmd.frame_seq > 0 else "arbiter_cmds" if cmd.seq > 0 else "foreign_cmds"
        if kind == "servo_cmds":
            latch.twist(cmd.v_c, cmd.w_c)  # zero while held: counted in latch.zeroed
        with lock:
            seen[kind] += 1
            seen["held"], seen["zeroed"] = latch.held, latch.zeroed
    def on_control(sample):
        now = time.time_ns()
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        with lock:
            if key.endswith("/ping"):
                seen["pings"].append((now - int(payload)) / 1e3)
            else:
                seen["modes"].append(payload.decode())
    def on_health(sample):
        health = Health.decode(sample.payload.to_bytes())
        with lock:
            if str(sample.key_expr).endswith("/router"):
                seen["router_rejected"] = health.rejected
            else:
                seen["bridge_level"] = health.level
    subs = [
        base.declare_subscriber(topics.cmd_vel(robot), on_cmd),
        base.declare_subscriber(topics.control_all(robot), on_control),
        base.declare_subscriber(topics.health(robot, "router"), on_health),
        base.declare_subscriber(topics.health(robot, "ros2-bridge"), on_health),
    ]
    cmd_pub = servo.declare_publisher(topics.cmd_vel(robot))
    odom_pub = servo.declare_publisher(topics.odometry(robot))
    state_pub = servo.declare_publisher(topics.servo_state(robot))
    health_pub = servo.declare_publisher(topics.health(robot, "servo"))
    seq = 0
    try:
        while True:
            seq += 1
            now = time.time_ns()
            cmd_pub.put(VelocityCommand(now, seq, 0.1, 0.0, now, seq).encode())
            odom_pub.put(Odometry(now, seq, 0.01 * seq, 0.0, 0.0, 0.1, 0.0).encode())
            state_pub.put(ServoState(now, seq, now, 1, 0, True, 4, 0, 0.02 * seq, 0.0, -0.5, 0.1,
                                     1.0, 0.0, 0.0, 1.0, 1.0, 0.0).encode())
            if seq % 10 == 0:
                health_pub.put(Health(now, seq, 0, b"servo", seq, seq, 0, 0, 50.0).encode())
                with lock:
                    print(json.dumps(seen | {"pings": len(seen["pings"]), "ping_us": seen["pings"][-500:]}),
                          flush=True)
            time.sleep(0.02)
    finally:
        servo.close(); base.close()
    """
)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("pki")
    ca = make_ca(folder, "wmr-ca")
    make_leaf(folder, ca, ROBOT, ips=(ROBOT_IP, "127.0.0.1"))
    for cn in ("station1", "viewer", "wmr2"):
        make_leaf(folder, ca, cn)
    make_leaf(folder, make_ca(folder, "other-ca"), "mallory")
    return folder


def robot_config(pki: Path, folder: Path, **extra: Any) -> Path:
    from wmr_hil.config import dump_toml

    zenoh = {
        "mode": "peer",
        "connect": ["tcp/127.0.0.1:7447"],
        "listen": ["tcp/127.0.0.1:0"],
        "router_listen": [f"tls/{ROBOT_IP}:{TLS_PORT}"],
        "tls_root_ca": str(pki / "wmr-ca.pem"),
        "tls_certificate": str(pki / f"{ROBOT}.pem"),
        "tls_private_key": str(pki / f"{ROBOT}.key"),
        "commanders": ["station1"],
        "observers": ["viewer"],
        "fleet": ["wmr2"],
    } | extra
    path = folder / "robot.toml"
    path.write_text(dump_toml({"robot": {"name": ROBOT}, "zenoh": zenoh}))
    return path


def station_config(pki: Path, folder: Path, cn: str) -> Path:
    from wmr_hil.config import dump_toml

    zenoh = {
        "mode": "client",
        "connect": [f"tls/{ROBOT_IP}:{TLS_PORT}"],
        "tls_root_ca": str(pki / "wmr-ca.pem"),
        "tls_certificate": str(pki / f"{cn}.pem"),
        "tls_private_key": str(pki / f"{cn}.key"),
    }
    path = folder / f"station-{cn}.toml"
    path.write_text(dump_toml({"robot": {"name": ROBOT}, "zenoh": zenoh}))
    return path


class World:
    def __init__(self, hosts: Hosts, pki: Path, folder: Path) -> None:
        self.hosts, self.pki, self.folder = hosts, pki, folder
        self.procs: list[subprocess.Popen] = []
        self.router_log = folder / "router.log"

    def start(self) -> None:
        config = robot_config(self.pki, self.folder)
        with open(self.router_log, "w") as err:
            self.router = run_in(
                self.hosts.robot_ns,
                [sys.executable, "-m", "wmr_hil.cli", "router", "--config", str(config)],
                stdout=subprocess.DEVNULL,
                stderr=err,
            )
        self.procs.append(self.router)
        script = self.folder / "robot_stand_in.py"
        script.write_text(ROBOT_STAND_IN)
        stand_in = run_in(self.hosts.robot_ns, [sys.executable, str(script), ROBOT], stdout=subprocess.PIPE)
        self.procs.append(stand_in)
        self.robot = Lines(stand_in)
        with open(self.folder / "bridge.log", "w") as err:
            bridge = run_in(
                self.hosts.robot_ns,
                [sys.executable, "-m", "wmr_hil.cli", "ros2-bridge", "--config", str(config)],
                stdout=subprocess.DEVNULL,
                stderr=err,
            )
        self.procs.append(bridge)
        self.robot.wait(
            lambda s: s["servo_cmds"] > 5 and s["router_rejected"] is not None and s["bridge_level"] is not None
        )

    def station(self, cn: str, *args: str) -> subprocess.Popen:
        config = station_config(self.pki, self.folder, cn)
        proc = run_in(
            self.hosts.station_ns,
            [sys.executable, "-m", "wmr_hil.cli", "station", "--config", str(config), "--json", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        self.procs.append(proc)
        return proc

    def client_script(self, cn: str, code: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        """Run ``code`` in the station's namespace with ``settings`` (a ZenohSettings for ``cn``) defined."""
        config = station_config(self.pki, self.folder, cn)
        head = textwrap.dedent(
            f"""
            import json, sys, time
            from wmr_hil.config import load_toml, section
            from wmr_hil.transport import ZenohSettings, open_session
            settings = section(ZenohSettings, load_toml({str(config)!r}), "zenoh")
            """
        )
        return subprocess.run(
            ["ip", "netns", "exec", self.hosts.station_ns, sys.executable, "-c", head + textwrap.dedent(code), *args],
            capture_output=True,
            text=True,
            timeout=timeout,
        )

    def stop(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


@pytest.fixture(scope="module")
def world(pki: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[World]:
    hosts = Hosts()
    try:
        hosts.up()
    except subprocess.CalledProcessError as err:
        hosts.down()
        pytest.skip(f"cannot make the namespaces and veth pair: {err.stderr}")
    w = World(hosts, pki, tmp_path_factory.mktemp("world"))
    try:
        w.start()
        yield w
    finally:
        w.stop()
        hosts.down()


def _finish(proc: subprocess.Popen, timeout: float = 60) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def test_plain_tcp_beyond_loopback_is_refused_at_start(tmp_path: Path, pki: Path) -> None:
    config = robot_config(pki, tmp_path, router_listen=[f"tcp/{ROBOT_IP}:{TLS_PORT}"])
    run = subprocess.run(
        [sys.executable, "-m", "wmr_hil.cli", "router", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert run.returncode == 2
    assert "router_listen" in run.stderr and "allow_plain_tcp" in run.stderr


def test_the_station_sees_the_robot_across_the_link(world: World) -> None:
    code, out, err = _finish(world.station("viewer", "--duration", "3", "--period", "0.5"))
    assert code == 0, err
    last = json.loads(out.strip().splitlines()[-1])
    assert last["linked"] and last["rejected"] == 0
    assert last["servo"]["mode"] == "RUNNING" and last["odometry"]["seq"] > 0
    assert last["health"]["servo"]["level"] == "OK" and "router" in last["health"]


def test_a_put_without_the_right_identity_is_denied_and_counted(world: World) -> None:
    before = world.robot.last()
    code, _, err = _finish(world.station("viewer", "--stop", "--duration", "0"))
    assert code == 0, err
    # Both denied and counted: the zero command and the mode request.
    after = world.robot.wait(lambda s: s["router_rejected"] >= before["router_rejected"] + 2)
    assert after["foreign_cmds"] == before["foreign_cmds"], "an observer's command reached the robot"
    assert after["modes"] == before["modes"]
    assert "access control denied a put on wmr/wmr1/servo/cmd_vel from 'viewer'" in world.router_log.read_text()


def test_a_commander_stops_the_robot_only_a_commander_sets_it_running_again(world: World) -> None:
    before = world.robot.last()
    code, _, err = _finish(world.station("station1", "--stop", "--duration", "0"))
    assert code == 0, err
    after = world.robot.wait(lambda s: s["foreign_cmds"] > before["foreign_cmds"] and "stop" in s["modes"])
    assert after["router_rejected"] == before["router_rejected"]
    # the ROS 2 bridge's arbiter latched the stop: zero commands from it, its health WARN
    held = world.robot.wait(lambda s: s["bridge_level"] == 1 and s["arbiter_cmds"] > after["arbiter_cmds"] + 5)
    # the driver's latch holds too: the servo's commands keep coming and are zeroed
    held = world.robot.wait(lambda s: s["held"] and s["zeroed"] > held["zeroed"] + 5)
    # an identity outside the commanders cannot resume: its run is denied, counted, and the stop stands
    code, _, err = _finish(world.station("viewer", "--mode", "run", "--duration", "0"))
    assert code == 0, err
    denied = world.robot.wait(lambda s: s["router_rejected"] >= held["router_rejected"] + 1)
    assert denied["modes"] == held["modes"] and denied["modes"][-1] == "stop"
    world.robot.wait(
        lambda s: (
            s["bridge_level"] == 1
            and s["arbiter_cmds"] > denied["arbiter_cmds"] + 5
            and s["held"]
            and s["zeroed"] > denied["zeroed"] + 5
        )
    )
    code, _, err = _finish(world.station("station1", "--mode", "run", "--duration", "0"))
    assert code == 0, err
    resumed = world.robot.wait(lambda s: s["modes"][-1] == "run" and s["bridge_level"] == 0 and not s["held"])
    time.sleep(0.5)
    assert world.robot.last()["zeroed"] == resumed["zeroed"]  # the servo's commands drive again


def test_another_robot_reads_odometry_and_not_commands(world: World) -> None:
    code = """
        from wmr_hil import topics
        got = {"odom": 0, "cmd": 0}
        with open_session(settings) as s:
            s.declare_subscriber(topics.odometry("wmr1"), lambda _: got.__setitem__("odom", got["odom"] + 1))
            s.declare_subscriber(topics.cmd_vel("wmr1"), lambda _: got.__setitem__("cmd", got["cmd"] + 1))
            time.sleep(2.0)
        print(json.dumps(got))
        """
    run = world.client_script("wmr2", code)
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["odom"] > 10 and got["cmd"] == 0


#: A ROS 2 node on the station's host, as rmw_zenoh puts it (a plain session: CDR, its key, the 33-byte
#: attachment): reads /odom and the graph, then puts N Twists on /cmd_vel; prints what it got.
ROS_NODE = """
    import struct
    from wmr_hil import ros2
    n = int(sys.argv[1])
    odom_key = ros2.topic_key(0, "/odom", "nav_msgs/msg/Odometry")
    got = {"odom": 0, "graph": 0, "matched": False}
    with open_session(settings) as s:
        s.declare_subscriber(odom_key, lambda _: got.__setitem__("odom", got["odom"] + 1))
        got["graph"] = sum(1 for r in s.liveliness().get("@ros2_lv/0/**", timeout=3.0) if r.ok)
        pub = s.declare_publisher(ros2.topic_key(0, "/cmd_vel", "geometry_msgs/msg/Twist"))
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        got["matched"] = pub.matching_status.matching
        for seq in range(1, n + 1):
            attachment = struct.pack("<qqB16s", seq, time.time_ns(), 16, b"\x42" * 16)
            pub.put(ros2.Twist(0.2).encode(), attachment=attachment)
            time.sleep(0.05)
        time.sleep(1.0)
    print(json.dumps(got))
    """


def _ros_node(world: World, cn: str, n: int) -> dict[str, Any]:
    run = world.client_script(cn, ROS_NODE, str(n))
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_ros2_from_the_station_s_host_only_a_commander_s_twist_drives(world: World) -> None:
    """The router's policy for the ROS 2 keys (``access_control_policy``: domain 0, teleop /cmd_vel): an
    observer reads /odom and the graph and its Twists are denied and counted, never reaching the
    bridge; a commander's reach it (the bridge's teleop commands, "arbiter_cmds"); another robot
    reads none of the ROS topics."""
    before = world.robot.last()
    seen = _ros_node(world, "viewer", 5)
    assert seen["odom"] > 10 and seen["graph"] >= 4, seen  # the bridge's node, publishers, subscription
    assert seen["matched"], "the router told the observer of the bridge's subscription (else its put stays home)"
    denied = world.robot.wait(lambda s: s["router_rejected"] >= before["router_rejected"] + 5)
    assert denied["arbiter_cmds"] == before["arbiter_cmds"], "an observer's Twist reached the bridge"
    assert "access control denied a put on 0/cmd_vel/geometry_msgs::msg::dds_::Twist_/" in world.router_log.read_text()

    seen = _ros_node(world, "station1", 5)
    assert seen["odom"] > 10 and seen["matched"]
    # teleop: the bridge's commands, re-sent until teleop_timeout, then a zero
    after = world.robot.wait(lambda s: s["arbiter_cmds"] >= denied["arbiter_cmds"] + 5)
    assert after["router_rejected"] == denied["router_rejected"]
    fleet = _ros_node(world, "wmr2", 0)
    assert fleet["odom"] == 0 and fleet["graph"] == 0, fleet


def test_a_wrong_certificate_is_refused(world: World) -> None:
    before = world.robot.last()
    config = station_config(world.pki, world.folder, "mallory")
    text = config.read_text().replace(str(world.pki / "wmr-ca.pem"), str(world.pki / "other-ca.pem"))
    config.write_text(text)  # mallory trusts its own CA: the robot's certificate fails too
    proc = run_in(
        world.hosts.station_ns,
        [sys.executable, "-m", "wmr_hil.cli", "station", "--config", str(config), "--stop", "--duration", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    code, _, err = _finish(proc)
    assert code == 1 and "cannot open a Zenoh session" in err
    # A certificate of another CA, presented to a station that trusts the robot's CA: refused by the robot.
    code_trusting = """
        try:
            open_session(settings).close()
        except Exception as err:
            print("refused", err)
        else:
            print("accepted")
        """
    mixed = station_config(world.pki, world.folder, "mallory")  # trusts wmr-ca, presents other-ca's cert
    run = world.client_script("mallory", code_trusting)
    assert mixed.exists() and run.stdout.startswith("refused"), run.stdout + run.stderr
    assert world.robot.last()["foreign_cmds"] == before["foreign_cmds"]


def test_the_robot_drives_on_while_the_link_is_down_and_the_station_reconnects(world: World) -> None:
    watch = world.station("viewer", "--duration", "40", "--period", "0.5")
    lines = Lines(watch)
    lines.wait(lambda s: s["linked"] and s["samples"] > 0)
    world.hosts.link(False)
    try:
        lines.wait(lambda s: not s["linked"], timeout=20)
        during = world.robot.last()["servo_cmds"]
        time.sleep(1.5)
        assert world.robot.last()["servo_cmds"] > during, "the robot's own commands stopped with the station's link"
        samples_down = lines.last()["samples"]
    finally:
        world.hosts.link(True)
    back = lines.wait(lambda s: s["linked"] and s["samples"] > samples_down + 10, timeout=30)
    assert back["servo"]["mode"] == "RUNNING"
    watch.terminate()
    watch.wait(10)


def test_figures_latency_across_the_link_and_the_cost_of_a_denied_put(world: World) -> None:
    """Printed, not asserted: the station-to-robot latency and what a denied put costs the router."""
    n = 200
    ping = """
        from wmr_hil import topics
        import zenoh
        n = int(sys.argv[1]); key = sys.argv[2]
        with open_session(settings) as s:
            pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 5
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)
            t0 = time.process_time()
            for _ in range(n):
                pub.put(str(time.time_ns()).encode())
                time.sleep(0.005)
            print(json.dumps({"cpu_s": time.process_time() - t0}))
        """
    before = world.robot.last()
    run = world.client_script("station1", ping, str(n), f"wmr/{ROBOT}/control/ping")
    assert run.returncode == 0, run.stderr
    after = world.robot.wait(lambda s: s["pings"] >= before["pings"] + n * 0.9)
    median = statistics.median(after["ping_us"][-n:])

    def router_cpu() -> float:  # "ip netns exec" execs the router: its pid is the router's
        fields = Path(f"/proc/{world.router.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    denied_n = 2000
    cpu0, rejected0 = router_cpu(), world.robot.last()["router_rejected"]
    fast = """
        import zenoh
        n = int(sys.argv[1])
        with open_session(settings) as s:
            pub = s.declare_publisher("wmr/wmr1/servo/cmd_vel", congestion_control=zenoh.CongestionControl.BLOCK)
            for _ in range(n):
                pub.put(b"denied")
                time.sleep(0.001)
        """
    run = world.client_script("viewer", fast, str(denied_n))
    assert run.returncode == 0, run.stderr
    after_denied = world.robot.wait(lambda s: s["router_rejected"] >= rejected0 + denied_n * 0.9, timeout=30)
    cpu1 = router_cpu()
    idle0 = router_cpu()
    time.sleep(denied_n * 0.0012)
    idle = router_cpu() - idle0
    per_put = (cpu1 - cpu0 - idle) / denied_n * 1e6
    print(
        f"\nstation -> robot one-way over the veth link (TLS, through the router): median {median:.0f} us "
        f"of {n} puts (p90 {statistics.quantiles(after['ping_us'][-n:], n=10)[-1]:.0f} us); "
        f"a denied put costs the router ~{per_put:.0f} us CPU (over {denied_n}, idle subtracted); "
        f"commands that reached the robot from it: {after_denied['foreign_cmds'] - after['foreign_cmds']}"
    )
    assert after_denied["foreign_cmds"] == after["foreign_cmds"]
