"""``wmr-hil bench faults``: the stack driving, each fault injected, the wire watched independently.

    wmr-hil bench faults [--quick] [--repeat 3] [--json faults.json] [--keep DIR] [--only NAME,...] [--payloads N]

For each fault and each repetition a fresh stack (the demo's processes and config,
``wmr_hil.nodes.demo``, started by its supervisor) drives the simulated robot towards its goal
(~0.3 m/s); once the wire shows non-zero wheel commands the fault is injected. A separate Zenoh
session (``WireObserver``) reads the CAN-over-Zenoh frames of the bus and decodes them with the
DBC: the wheel command frames (0x100), and BASE_STATUS (its CmdTimeout bit tells when the base
itself stopped, when the driver is the process at fault). It is independent of every process of
the stack: it reads what reached the base's bus.

Per fault the table gives the time from the injection to the first zero wheel command on the wire
(min/median/max over the repetitions; in frames too, where the driver still sends), whether it
stays zero until the recovery action (SIGCONT, the router started again) or the end of the window,
whether non-zero commands came back after the recovery, and the first warning each process logged
after the injection. ``--json`` writes every trial.

Faults: SIGKILL and SIGSTOP/SIGCONT of the servo, the camera, the driver and the simulated base; the
router killed and started again; the target lost and the camera unplugged; bad payloads (random and
mutated copies of real messages, ``--payloads`` per topic, 2000 by default) while driving and while
stopped; every core saturated by a load generator (the gap between command frames measured, with the
driver at SCHED_OTHER and, as root, at SCHED_FIFO 20 as its unit sets); the composed layout (``wmr-hil
robot``: camera, servo and driver in one process) killed and frozen, and its base killed.

The CAN interface taken down and up (``ip link``) and a full tx queue (a ``pfifo`` qdisc of limit 0:
every send fails with ENOBUFS) need SocketCAN and root: offered where vcan0 is up (the VM,
tests/vm/README.md), a skip line naming why elsewhere. Their stack is ``LinkRun``: the driver and
the simulated base as processes on socketcan:vcan0, the bench commanding 0.3 m/s as the servo (it
holds the servo role), the wire read on a socket of its own (``VcanWire``). Nothing reaches the wire
while the link is lost, so their row says what did when it came back: the first wheel command
(zero, never the last one from before), whether non-zero ones resumed, and how far the base moved
meanwhile (its own command timeout stops it).

The target lost and the camera unplugged need a camera whose picture the bench can change while it
runs: for those two the stack's camera is the ``opencv`` backend on an image sequence
(``ImageSequence``) whose every file is a link to one picture, the target as the simulated camera
draws it from the start pose. The robot drives on that one view (open loop, for the seconds of a
trial); the bench then points the link at the same scene turned half a turn away (no point in view:
the camera publishes tracks without points, the servo's mode LOST) or at no file at all (each read
fails: the camera's DeviceError, "camera failing ... (retrying)"), and back to recover. Each fault's
stop category (docs/faults.md) is in the table, and the frames bear it out: a cut goes from driving
to zero in one frame, a controlled stop ramps (``ramp_frames``: non-zero frames each below the one
before, ending at the first zero one).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import math
import multiprocessing
import os
import random
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import can
import zenoh

from wmr_hil import topics
from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.command_gate import ServoRole
from wmr_hil.config import dump_toml
from wmr_hil.drivers.can_bus import socketcan_missing
from wmr_hil.drivers.can_protocol import BaseProtocol
from wmr_hil.kinematics.drive import DriveKind
from wmr_hil.launch.monitor import open_monitor_session
from wmr_hil.messages import CanFrameMsg, MessageError, TruePose, VelocityCommand
from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict

log = logging.getLogger("wmr_hil.bench.faults")

#: s of driving (non-zero wheel commands on the wire) before the fault.
DRIVE_BEFORE = 1.0
#: s watched after the injection (and again after the recovery action).
WINDOW = 1.5
#: s a stack has to show non-zero wheel commands after its start.
START_TIMEOUT = 30.0
#: Payloads per topic in the bad-payload faults (``--payloads``; the issue's full run is 100000).
BAD_PAYLOADS = 2000
BAD_PAYLOADS_QUICK = 300
#: Frames of the image sequence the camera reads in the target and camera faults: 2 min at 30 fps,
#: more than the stack's start, the drive and the windows take.
SEQUENCE_FRAMES = 3600
#: characters of each process's first warning in the table (the JSON has 100)
LOGGED_CHARS = 60
#: The SocketCAN interface of the link faults, and the s their stack has to drive (the VM is emulated:
#: its three processes starting at once on a loaded host took more than 120 s to import).
VCAN = "vcan0"
LINK_START_TIMEOUT = 300.0
#: m/s the bench commands as the servo in the link faults, and at what rate (the camera's)
LINK_V = 0.3
LINK_COMMAND_HZ = 30.0


@dataclass
class WireFrame:
    """One frame seen on the bus: the sender's stamp (CLOCK_REALTIME ns), what it says."""

    stamp_ns: int
    kind: str  # "cmd" | "status"
    zero: bool  # cmd: both wheel values 0 (or disabled); status: CmdTimeout set (the base stopped)
    sender: int
    a: float = 0.0  # cmd: the two axis values (DBC units), whose magnitudes show a ramp
    b: float = 0.0


class WireObserver:
    """The bus as the base sees it: command and status frames decoded with the DBC, on its own session."""

    def __init__(self, session: zenoh.Session, robot: str, channel: str = "can0", kind: str = "synchro") -> None:
        self.protocol = BaseProtocol(DriveKind(kind))
        self.frames: list[WireFrame] = []
        self.commands: list[tuple[int, bytes]] = []  # cmd_vel payloads seen (for mutation), newest last
        self.tracks: list[bytes] = []
        self.poses: list[tuple[int, float, float]] = []  # the simulated base's true pose: stamp, x, y
        self.forged: set[bytes] = set()  # what the bench itself put on the true pose's key (a flood)
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(topics.can_bus(robot, channel), self._on_frame),
            session.declare_subscriber(topics.cmd_vel(robot), self._on_cmd),
            session.declare_subscriber(topics.tracks(robot, "cam0"), self._on_tracks),
            session.declare_subscriber(topics.true_pose(robot), self._on_pose),
        ]

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            f = CanFrameMsg.decode(sample.payload.to_bytes())
        except MessageError:
            return
        msg = can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=f.is_extended_id)
        self._add(f.stamp_ns, msg, f.sender)

    def _add(self, stamp_ns: int, msg: can.Message, sender: int) -> None:
        """Record ``msg`` if it is a command or status frame (one that does not decode is not)."""
        try:
            if msg.arbitration_id == self.protocol.command_id:
                cmd = self.protocol.decode_command(msg)
                zero = not cmd.enable or (cmd.a == 0 and cmd.b == 0)
                frame = WireFrame(stamp_ns, "cmd", zero, sender, cmd.a, cmd.b)
            elif msg.arbitration_id == self.protocol.status_id:
                frame = WireFrame(stamp_ns, "status", self.protocol.decode_status(msg).cmd_timeout, sender)
            else:
                return
        except MessageError:
            return
        with self._lock:
            self.frames.append(frame)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.commands.append((time.time_ns(), sample.payload.to_bytes()))
            del self.commands[:-50]

    def _on_tracks(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.tracks.append(sample.payload.to_bytes())
            del self.tracks[:-50]

    def _on_pose(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if payload in self.forged:
            return
        try:
            pose = TruePose.decode(payload)
        except MessageError:
            return
        with self._lock:
            self.poses.append((pose.stamp_ns, pose.x, pose.y))

    def travelled(self, since_ns: int, until_ns: int) -> float | None:
        """m the simulated base moved between two stamps (its true path's length); None: no pose then."""
        with self._lock:
            path = [(x, y) for t, x, y in self.poses if since_ns <= t < until_ns]
        if len(path) < 2:
            return None
        return sum(math.dist(p, q) for p, q in itertools.pairwise(path))

    def snapshot(self, kind: str, since_ns: int, until_ns: int | None = None) -> list[WireFrame]:
        with self._lock:
            return [
                f
                for f in self.frames
                if f.kind == kind and f.stamp_ns >= since_ns and (until_ns is None or f.stamp_ns < until_ns)
            ]

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()


class VcanWire(WireObserver):
    """The observer of the link faults: the frames on SocketCAN ``channel`` from a socket of its own
    (stamped by the kernel on receipt), the rest (the base's true pose) on Zenoh as ``WireObserver``."""

    def __init__(self, session: zenoh.Session, robot: str, channel: str = VCAN) -> None:
        super().__init__(session, robot, channel)
        ids = (self.protocol.command_id, self.protocol.status_id)
        self._bus = can.Bus(
            interface="socketcan",
            channel=channel,
            can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids],
        )
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(0.1)
            except can.CanError:  # the interface went down under the socket: reported once, then it waits
                continue
            if msg is not None:
                self._add(round(msg.timestamp * 1e9), msg, 0)

    def close(self) -> None:
        self._stop.set()
        self._reader.join(2)
        self._bus.shutdown()
        super().close()


@dataclass
class Trial:
    """One injection of one fault."""

    fault: str
    ms_to_zero: float | None  # None: never zero within the window
    frames_to_zero: int | None  # non-zero command frames after the injection before the first zero one
    stays_zero: bool
    recovered: bool | None  # None: no recovery action for this fault
    max_gap_periods: float | None = None  # the load faults: the largest gap between command frames
    logged: dict[str, str] = field(default_factory=dict)
    note: str = ""
    nonzero_frames: int | None = None  # faults the driver does not stop for: non-zero frames in the window
    ramp_frames: int | None = None  # non-zero frames each below the one before, ending at the first zero one
    moved_m: float | None = None  # m the simulated base moved from the injection (a flood's start) to the recovery
    payloads: int | None = None  # the bad-payload faults: per topic
    flood_s: float | None = None  # and how long putting them took
    exited: list[str] = field(default_factory=list)  # processes that exited, but the one at fault
    stop: str = ""  # the fault's stop category (Fault.stop)
    first_after_zero: bool | None = None  # the link faults: the first wheel command after the link was back


@dataclass(frozen=True)
class Fault:
    """How to inject one fault into a running stack (``FaultRun``), and how to recover from it."""

    name: str
    inject: Callable[[FaultRun], None]
    recover: Callable[[FaultRun], None] | None = None
    judge: str = "cmd"  # "cmd": the driver's frames go to zero; "status": the base's CmdTimeout; "none"
    quick: bool = False  # in the CI subset
    target: str = ""  # the process the fault is done to (its exit is the fault, not a finding)
    stop: str = "cut"  # its stop category (docs/faults.md): "cut", "controlled", "the base's", "none"
    images: bool = False  # the camera on an image sequence the bench can change (ImageSequence)
    spared: tuple[str, ...] = ("servo",)  # processes whose exit is not a finding (besides the target)
    layout: str = "processes"  # the demo's layout ([demo] layout): "composed" is `wmr-hil robot`
    link: bool = False  # on SocketCAN vcan0 (``LinkRun``): offered only where it is up and we are root


class ImageSequence:
    """The camera's source for the target and camera faults: ``SEQUENCE_FRAMES`` files ``f_NNNNN.png``
    in ``folder``, each a link to ``current.png``, itself a link to one of the pictures: ``view.png``
    (the target as the simulated camera draws it from the start pose), ``away.png`` (from the start
    pose turned half a turn: no point in view) or a name that does not exist (every read fails). The
    ``opencv`` backend reads one file per frame, so ``show`` changes its picture from the next frame on."""

    PICTURES = ("view.png", "away.png")

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.source = folder / "f_%05d.png"

    def prepare(self, data: dict[str, Any]) -> None:
        """Draw the pictures, link the frames, and set [grabber] of the scenario ``data`` to read them."""
        import cv2

        from wmr_hil.drivers.camera import grabber_settings
        from wmr_hil.kinematics.unicycle import Pose2D
        from wmr_hil.nodes.camera import scene_from_config
        from wmr_hil.nodes.demo import process_config
        from wmr_hil.sim_backends.sim_camera import SimSettings, board_renderer

        self.folder.mkdir(parents=True, exist_ok=True)
        doc = process_config(data, scenario_from_dict(data), self.folder, "images", "tcp/127.0.0.1:0")
        scene = scene_from_config(doc)
        renderer = board_renderer(grabber_settings(doc), SimSettings(), scene)
        start = scene.start
        cv2.imwrite(str(self.folder / "view.png"), renderer.render(start))
        cv2.imwrite(str(self.folder / "away.png"), renderer.render(Pose2D(start.x, start.y, start.theta + math.pi)))
        self.show("view.png")
        for k in range(SEQUENCE_FRAMES):
            os.symlink("current.png", self.folder / f"f_{k:05d}.png")
        data["grabber"] = {"backend": "opencv", "opencv": {"source": str(self.source)}}
        # One view for the whole trial: the law makes no progress on it, which is not what is judged.
        data["controller"] = {**data.get("controller", {}), "envelope_progress_time": 600.0}

    def show(self, picture: str) -> None:
        """Point ``current.png`` at ``picture`` (atomically: a read sees the old picture or the new one)."""
        link = self.folder / "current.png.new"
        with contextlib.suppress(FileNotFoundError):
            link.unlink()
        os.symlink(picture, link)
        os.replace(link, self.folder / "current.png")


class StackRun:
    """What every trial's stack shares: its processes (``children``: each with ``verb``, ``proc`` and
    ``log_path``), the wire observed, the wait for driving, the logs read since the injection."""

    start_timeout = START_TIMEOUT
    wire: WireObserver | None = None

    @property
    def children(self) -> list[Any]:
        raise NotImplementedError

    def dead(self) -> Any:
        """The first process that has exited, or None."""
        return next((c for c in self.children if c.proc.poll() is not None), None)

    def pid(self, verb: str) -> int:
        return [c for c in self.children if c.verb == verb][-1].proc.pid

    def signal(self, verb: str, sig: signal.Signals) -> None:
        os.kill(self.pid(verb), sig)

    def wait_driving(self) -> None:
        """Until the wire has shown non-zero wheel commands for DRIVE_BEFORE s."""
        assert self.wire is not None
        deadline = time.monotonic() + self.start_timeout
        first: int | None = None
        while time.monotonic() < deadline:
            dead = self.dead()
            if dead is not None:
                raise RuntimeError(f"{dead.verb} exited with {dead.proc.returncode} before the fault")
            moving = [f for f in self.wire.snapshot("cmd", 0) if not f.zero]
            if moving and first is None:
                first = moving[0].stamp_ns
            if first is not None and time.time_ns() - first > DRIVE_BEFORE * 1e9:
                return
            time.sleep(0.05)
        raise RuntimeError("the robot never drove")

    def mark_logs(self) -> None:
        self._log_offsets = {c.verb: c.log_path.stat().st_size for c in self.children if c.log_path.exists()}

    def _lines_since_mark(self, child: Any) -> list[str]:
        with contextlib.suppress(OSError), open(child.log_path, "rb") as f:
            f.seek(getattr(self, "_log_offsets", {}).get(child.verb, 0))
            return f.read().decode("utf-8", "replace").splitlines()
        return []

    def logged_since_mark(self) -> dict[str, str]:
        """The first warning or error each process logged since ``mark_logs``, or the servo's first
        mode change (INFO: a lost target is a mode, not a failure of the servo)."""
        out: dict[str, str] = {}
        for child in self.children:
            for line in self._lines_since_mark(child):
                if " WARNING " in line or " ERROR " in line or " INFO mode " in line:
                    text = line.split(" WARNING ", 1)[-1].split(" ERROR ", 1)[-1].split(" INFO ", 1)[-1]
                    out.setdefault(child.verb, text[:100])
                    break
        return out

    def count_logged(self, verb: str, text: str) -> int:
        """Lines of ``verb``'s log since ``mark_logs`` that contain ``text``."""
        return sum(text in line for c in self.children if c.verb == verb for line in self._lines_since_mark(c))


class FaultRun(StackRun):
    """One stack of the demo (``layout``: "processes" or "composed"), driving, its wire observed."""

    def __init__(self, root: Path, name: str, images: bool = False, layout: str = "processes") -> None:
        data = demo_scenario_dict()
        self.images = ImageSequence(root / name / "images") if images else None
        if self.images is not None:
            self.images.prepare(data)
        settings = DemoSettings(timeout=120.0, layout=layout)
        self.demo = Demo(scenario_from_dict(data), data, root / name, settings)
        self.session: zenoh.Session | None = None
        self.config: Path | None = None
        self.flood_s: float | None = None  # a bad-payload fault: s its flood took
        self.flood_started_ns: int | None = None  # and when it began (CLOCK_REALTIME)

    @property
    def children(self) -> list[Any]:
        return list(self.demo.children)

    def __enter__(self) -> FaultRun:
        self.config = self.demo.prepare()
        self.demo.start(self.config)
        self.session = open_monitor_session(self.demo.endpoint, START_TIMEOUT, lambda: self.dead() is not None)
        self.wire = WireObserver(self.session, self.demo.robot)
        return self

    def __exit__(self, *exc: object) -> None:
        for child in self.demo.children:  # a stopped child must be continued to hear SIGTERM
            with contextlib.suppress(ProcessLookupError):
                os.kill(child.proc.pid, signal.SIGCONT)
        if self.wire is not None:
            self.wire.close()
        if self.session is not None:
            self.session.close()
        self.demo.stop_children()


class Child(NamedTuple):
    """One process of a ``LinkRun``."""

    verb: str
    proc: subprocess.Popen
    log_path: Path


def _tool(name: str) -> str | None:
    """iproute2's ``ip`` or ``tc``: on PATH, or in the sbin folders a non-root PATH may lack."""
    return shutil.which(name) or next((p for p in (f"/usr/sbin/{name}", f"/sbin/{name}") if os.path.exists(p)), None)


def link_missing(channel: str = VCAN) -> str | None:
    """Why the link faults cannot run here (no SocketCAN ``channel``, not root, no iproute2), or None."""
    reason = socketcan_missing(channel)
    if reason:
        return reason
    if os.geteuid() != 0:
        return "not root (ip link and tc need CAP_NET_ADMIN)"
    missing = [t for t in ("ip", "tc") if _tool(t) is None]
    return f"no {' or '.join(missing)} (iproute2)" if missing else None


def _iproute(*argv: str) -> None:
    tool = _tool(argv[0])
    if tool is None:
        raise RuntimeError(f"no {argv[0]} (iproute2)")
    subprocess.run([tool, *argv[1:]], check=True, capture_output=True, timeout=30)


def restore_link(channel: str = VCAN) -> None:
    """``channel`` up, with its default queue: whatever a link fault left."""
    if _tool("ip") is not None:
        subprocess.run([_tool("ip") or "ip", "link", "set", channel, "up"], capture_output=True, timeout=30)
    if _tool("tc") is not None:
        subprocess.run([_tool("tc") or "tc", "qdisc", "del", "dev", channel, "root"], capture_output=True, timeout=30)


class LinkRun(StackRun):
    """The link faults' stack: a router, the simulated base and the driver as processes on
    socketcan:``channel``, the bench commanding LINK_V as the servo (holding its role, as ``bench
    can`` does) at LINK_COMMAND_HZ; the wire read on SocketCAN (``VcanWire``)."""

    start_timeout = LINK_START_TIMEOUT

    def __init__(self, root: Path, name: str, channel: str = VCAN) -> None:
        self.folder = root / name
        self.channel = channel
        self.robot = f"faults{os.getpid()}"
        with contextlib.closing(socket.socket()) as sock:
            sock.bind(("127.0.0.1", 0))
            self.endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
        self._children: list[Child] = []
        self.session: zenoh.Session | None = None
        self._stop = threading.Event()
        self._servo: threading.Thread | None = None
        self.config: Path | None = None
        self.flood_s = None
        self.flood_started_ns = None

    @property
    def children(self) -> list[Any]:
        return list(self._children)

    def _spawn(self, verb: str) -> None:
        log_path = self.folder / f"{verb}.log"
        with open(log_path, "wb") as out:
            proc = subprocess.Popen(
                [sys.executable, "-m", "wmr_hil.cli", verb, "--config", str(self.config)],
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        self._children.append(Child(verb, proc, log_path))

    def __enter__(self) -> LinkRun:
        self.folder.mkdir(parents=True, exist_ok=True)
        spec = f"socketcan:{self.channel}"
        self.config = self.folder / "config.toml"
        self.config.write_text(
            dump_toml(
                {
                    "robot": {"name": self.robot},
                    "zenoh": {"mode": "client", "connect": [self.endpoint]},
                    "base": {"can": spec},
                    "sim_base": {"can": spec},
                }
            )
        )
        try:
            for verb in ("router", "sim-base", "base"):
                self._spawn(verb)
            self.session = open_monitor_session(self.endpoint, self.start_timeout, lambda: self.dead() is not None)
            self.wire = VcanWire(self.session, self.robot, self.channel)
            self._servo = threading.Thread(target=self._command, args=(self.session,), daemon=True)
            self._servo.start()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _command(self, session: zenoh.Session) -> None:
        pub = session.declare_publisher(topics.cmd_vel(self.robot))
        role = ServoRole(session, self.robot, pub)  # the driver obeys only the role's holder
        for n in itertools.count(1):
            if self._stop.wait(1.0 / LINK_COMMAND_HZ):
                return
            now = time.time_ns()
            pub.put(VelocityCommand(now, n, LINK_V, 0.0, now, n).encode(), source_info=role.source_info(n))

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        restore_link(self.channel)
        if self._servo is not None:
            self._servo.join(2)
        for child in reversed(self._children):  # the driver first, the router last
            with contextlib.suppress(ProcessLookupError):
                os.kill(child.proc.pid, signal.SIGCONT)
            if child.proc.poll() is None:
                child.proc.terminate()
            try:
                child.proc.wait(10)
            except subprocess.TimeoutExpired:
                child.proc.kill()
        if self.wire is not None:
            self.wire.close()
        if self.session is not None:
            self.session.close()


# --- the faults ----------------------------------------------------------------------------------------


def _kill(verb: str) -> Callable[[FaultRun], None]:
    return lambda run: run.signal(verb, signal.SIGKILL)


def _stop(verb: str) -> Callable[[FaultRun], None]:
    return lambda run: run.signal(verb, signal.SIGSTOP)


def _cont(verb: str) -> Callable[[FaultRun], None]:
    return lambda run: run.signal(verb, signal.SIGCONT)


def _show(picture: str) -> Callable[[FaultRun], None]:
    def act(run: FaultRun) -> None:
        assert run.images is not None
        run.images.show(picture)

    return act


def _iproute_action(*argv: str) -> Callable[[StackRun], None]:
    return lambda run: _iproute(*argv)


def _restart_router(run: FaultRun) -> None:
    assert run.config is not None
    run.demo.supervisor.spawn("router", ["--config", str(run.config)])


def random_payloads(n: int, rng: random.Random) -> list[bytes]:
    return [rng.randbytes(rng.choice((0, 1, 2, 13, 50, 51, 64, 200, rng.randrange(300)))) for _ in range(n)]


def mutated(payloads: list[bytes], n: int, rng: random.Random) -> list[bytes]:
    """Copies of real messages with a few bytes flipped, cut or set to boundary values."""
    out = []
    for _ in range(n):
        p = bytearray(rng.choice(payloads)) if payloads else bytearray(rng.randbytes(50))
        for _ in range(rng.randint(1, 4)):
            if not p:
                break
            i = rng.randrange(len(p))
            p[i] = rng.choice((0x00, 0xFF, 0x7F, 0x80, rng.randrange(256)))
        if rng.random() < 0.2:
            p = p[: rng.randrange(len(p) + 1)]
        out.append(bytes(p))
    return out


def _flood(run: FaultRun, n: int) -> None:
    """Random and mutated payloads on cmd_vel, the tracks, the true pose and the CAN bus, ``n`` per
    topic from the bench's own session, made and put in batches (1e5 per topic fit in memory, but
    need not); the time it took goes to ``run.flood_s``."""
    assert run.session is not None and run.wire is not None
    rng = random.Random(17)
    started = time.monotonic()
    run.flood_started_ns = time.time_ns()
    robot = run.demo.robot
    with run.wire._lock:
        commands = [p for _t, p in run.wire.commands]
        tracks = list(run.wire.tracks)
    keys = {
        topics.cmd_vel(robot): commands,
        topics.tracks(robot, "cam0"): tracks,
        topics.true_pose(robot): [],
        topics.can_bus(robot, "can0"): [],
    }
    pose_key = topics.true_pose(robot)
    for key, real in keys.items():
        pub = run.session.declare_publisher(key)
        for done in range(0, n, FLOOD_BATCH):
            size = min(FLOOD_BATCH, n - done)
            batch = random_payloads(size // 2, rng) + mutated(real, size - size // 2, rng)
            if key == pose_key:  # the observer's path of the base must not count the forged poses
                run.wire.forged.update(batch)
            for payload in batch:
                pub.put(payload)
        pub.undeclare()
    run.flood_s = time.monotonic() - started


#: Payloads made and put at a time in a flood.
FLOOD_BATCH = 10_000


def _bad_payloads_stopped(n: int) -> Callable[[FaultRun], None]:
    def inject(run: FaultRun) -> None:
        run.signal("servo", signal.SIGKILL)  # the robot stands (the driver's watchdog), then the flood
        time.sleep(0.3)
        _flood(run, n)

    return inject


def _spin(stop_at: float) -> None:
    x = 0
    while time.monotonic() < stop_at:
        x += 1


def _load(seconds: float) -> Callable[[FaultRun], None]:
    def inject(run: FaultRun) -> None:
        stop_at = time.monotonic() + seconds
        ctx = multiprocessing.get_context("fork")
        workers = [ctx.Process(target=_spin, args=(stop_at,), daemon=True) for _ in range(os.cpu_count() or 1)]
        for w in workers:
            w.start()
        run.load_workers = workers  # type: ignore[attr-defined]

    return inject


def _realtime_driver(run: FaultRun) -> bool:
    """SCHED_FIFO 20 for every thread of the driver, as its unit sets (root only); True when set."""
    pid = run.pid("base")
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(20))
    except (PermissionError, OSError):
        return False
    return True


def faults(quick: bool, payloads: int | None = None) -> list[Fault]:
    """Every fault (``quick`` marks the CI subset); ``payloads`` per topic in the bad-payload faults
    (default BAD_PAYLOADS, BAD_PAYLOADS_QUICK with ``quick``)."""
    n = payloads if payloads is not None else (BAD_PAYLOADS_QUICK if quick else BAD_PAYLOADS)
    out = []
    for verb in ("servo", "camera", "base", "sim-base"):
        judge = "status" if verb == "base" else "cmd"
        # the driver killed: the base's own timeout; the base silent: the driver's cut (its feedback watch)
        stop = "the base's" if verb == "base" else "cut"
        out.append(
            Fault(
                f"SIGKILL {verb}", _kill(verb), judge=judge, quick=verb in ("servo", "camera"), target=verb, stop=stop
            )
        )
        out.append(
            Fault(
                f"SIGSTOP/SIGCONT {verb}",
                _stop(verb),
                _cont(verb),
                judge=judge,
                quick=verb == "servo",
                target=verb,
                stop=stop,
            )
        )
    out.append(
        Fault("router SIGKILL, restarted", _kill("router"), _restart_router, judge="none", target="router", stop="none")
    )
    out.append(
        Fault(
            "target lost (out of view)", _show("away.png"), _show("view.png"), stop="controlled", images=True, spared=()
        )
    )
    out.append(Fault("camera unplugged (its files gone)", _show("gone.png"), _show("view.png"), images=True, spared=()))
    out.append(
        Fault(
            f"bad payloads while driving ({n}/topic)", lambda run: _flood(run, n), judge="none", stop="none", spared=()
        )
    )
    out.append(
        Fault(
            f"bad payloads while stopped ({n}/topic)", _bad_payloads_stopped(n), quick=True, target="servo", spared=()
        )
    )
    out.append(Fault("every core saturated", _load(WINDOW), judge="load", stop="none"))
    out.append(Fault("every core saturated, driver SCHED_FIFO 20", _load(WINDOW), judge="load-rt", stop="none"))
    # The composed layout: camera, servo and driver die or freeze together, so the base's own timeout
    # stops it (as the driver killed); its base killed, the driver's watch cuts (as in the processes).
    composed = {"target": "robot", "layout": "composed", "spared": ()}
    out.append(Fault("SIGKILL robot (composed)", _kill("robot"), judge="status", stop="the base's", **composed))
    out.append(
        Fault(
            "SIGSTOP/SIGCONT robot (composed)",
            _stop("robot"),
            _cont("robot"),
            judge="status",
            stop="the base's",
            **composed,
        )
    )
    out.append(Fault("SIGKILL sim-base (composed)", _kill("sim-base"), target="sim-base", layout="composed", spared=()))
    # SocketCAN: the driver's output is zero while the link is lost, but nothing reaches the base, which
    # stops on its own timeout; the row judges what the wire shows when the link is back.
    link = {"judge": "link", "stop": "the base's", "link": True, "spared": ()}
    out.append(
        Fault(
            f"CAN interface down/up ({VCAN})",
            _iproute_action("ip", "link", "set", VCAN, "down"),
            _iproute_action("ip", "link", "set", VCAN, "up"),
            **link,
        )
    )
    out.append(
        Fault(
            f"CAN tx queue full (ENOBUFS, {VCAN})",
            _iproute_action("tc", "qdisc", "replace", "dev", VCAN, "root", "pfifo", "limit", "0"),
            _iproute_action("tc", "qdisc", "del", "dev", VCAN, "root"),
            **link,
        )
    )
    return out


# --- one trial -----------------------------------------------------------------------------------------


def run_trial(root: Path, fault: Fault, index: int) -> Trial:
    name = f"{fault.name.split()[0].replace('/', '-')}-{index}-{time.monotonic_ns() % 10**6}"
    stack = LinkRun(root, name) if fault.link else FaultRun(root, name, images=fault.images, layout=fault.layout)
    with stack as run:
        run.wait_driving()
        assert run.wire is not None
        realtime = fault.judge == "load-rt" and _realtime_driver(run)
        run.mark_logs()
        t0 = time.time_ns()
        fault.inject(run)
        t_injected = time.time_ns()  # the link faults: the link is lost from here (ip and tc have returned)
        time.sleep(WINDOW)
        t_recover = time.time_ns()
        recovered = None
        if fault.recover is not None:
            fault.recover(run)
            time.sleep(WINDOW + 2.0)
            later = run.wire.snapshot("cmd", t_recover)
            recovered = any(not f.zero for f in later)
        time.sleep(0.2)
        logged = run.logged_since_mark()
        spared = (fault.target, *fault.spared)
        exited = [c.verb for c in run.children if c.verb not in spared and c.proc.poll() is not None]
        trial = judge(fault, run.wire, t0, t_recover, recovered, logged, not exited, realtime, t_injected)
        if fault.link:  # the driver logs a lost link once per episode, however many frames failed
            episodes = run.count_logged("base", "wheel commands cannot be sent")
            if episodes != 1:
                trial.note = "; ".join(filter(None, [trial.note, f"the driver logged the loss {episodes} times"]))
        trial.exited = exited
        trial.stop = fault.stop
        # from the flood's start where there is one: a robot stopped first (the servo killed) moves on
        # for its stop, which is not the flood's doing; a link fault's from the loss (in the VM, ip and
        # tc take seconds to start, and the base drives on until they have run)
        since = run.flood_started_ns or (t_injected if fault.link else t0)
        trial.moved_m = run.wire.travelled(since, t_recover)
        if run.flood_s is not None:
            trial.flood_s = round(run.flood_s, 2)
        return trial


def judge(
    fault: Fault,
    wire: WireObserver,
    t0: int,
    t_recover: int,
    recovered: bool | None,
    logged: dict[str, str],
    alive: bool,
    realtime: bool = False,
    t_injected: int | None = None,
) -> Trial:
    """The trial's figures from the frames the wire showed between the injection and the recovery
    (the link faults: from ``t_injected``, when the link was lost, and the first frame after)."""
    note = "" if alive else "a process exited"
    if fault.judge == "link":
        during = wire.snapshot("cmd", t0 if t_injected is None else t_injected, t_recover)
        after = wire.snapshot("cmd", t_recover)
        first_zero = after[0].zero if after else None
        nonzero = sum(1 for f in during if not f.zero)
        if first_zero is None:
            note = note or "no frame after the link was back"
        trial = Trial(fault.name, None, None, nonzero == 0 and bool(first_zero), recovered, None, logged, note)
        trial.nonzero_frames, trial.first_after_zero = nonzero, first_zero
        return trial
    if fault.judge in ("load", "load-rt"):
        stamps = [f.stamp_ns for f in wire.snapshot("cmd", t0, t_recover)]
        gaps = [b - a for a, b in itertools.pairwise(stamps)]
        period_ns = 1e9 / 50.0
        worst = max(gaps) / period_ns if gaps else math.inf
        if fault.judge == "load-rt" and not realtime:
            note = "not root: the driver stayed SCHED_OTHER"
        return Trial(fault.name, None, None, True, None, round(worst, 2), logged, note)
    kind = "status" if fault.judge == "status" else "cmd"
    frames = wire.snapshot(kind, t0, t_recover)
    first_zero = next((i for i, f in enumerate(frames) if f.zero), None)
    if fault.judge == "none":
        nonzero = sum(1 for f in frames if not f.zero)
        return Trial(fault.name, None, None, True, recovered, None, logged, note, nonzero)
    if first_zero is None:
        return Trial(fault.name, None, None, False, recovered, None, logged, note or "never zero")
    ms = (frames[first_zero].stamp_ns - t0) / 1e6
    stays = all(f.zero for f in frames[first_zero:])
    counted = first_zero if kind == "cmd" else None
    ramp = ramp_frames(frames[:first_zero]) if kind == "cmd" else None
    return Trial(fault.name, round(ms, 1), counted, stays, recovered, None, logged, note, ramp_frames=ramp)


#: ramp_frames from which a stop counts as a ramp (a controlled stop) in the table.
RAMP_FRAMES = 3


def ramp_frames(before_zero: list[WireFrame]) -> int:
    """How many of the non-zero frames before the first zero one were a ramp: the last run of frames
    each with both axes' magnitudes at most the previous frame's and one of them below it. A cut is
    0 or 1 (the frame before zero still drives at the commanded speed; the driver sends each command
    and repeats it at its rate, so the servo's own slowing down repeats values); a controlled stop
    from 0.32 m/s at 1 m/s^2 over 50 Hz frames about 16 (``RAMP_FRAMES`` or more: a ramp)."""
    n = 0
    for prev, cur in itertools.pairwise(before_zero):
        down = (
            abs(cur.a) <= abs(prev.a)
            and abs(cur.b) <= abs(prev.b)
            and (abs(cur.a), abs(cur.b)) != (abs(prev.a), abs(prev.b))
        )
        n = n + 1 if down else 0
    return n


# --- the table -----------------------------------------------------------------------------------------


def _span(values: list[Any]) -> list[Any] | None:
    return [min(values), max(values)] if values else None


def summarize(trials: list[Trial]) -> list[dict[str, Any]]:
    rows: dict[str, list[Trial]] = {}
    for t in trials:
        rows.setdefault(t.fault, []).append(t)
    out = []
    for name, ts in rows.items():
        ms = [t.ms_to_zero for t in ts if t.ms_to_zero is not None]
        frames = [t.frames_to_zero for t in ts if t.frames_to_zero is not None]
        gaps = [t.max_gap_periods for t in ts if t.max_gap_periods is not None]
        nonzero = [t.nonzero_frames for t in ts if t.nonzero_frames is not None]
        moved = [t.moved_m for t in ts if t.moved_m is not None]
        logged: dict[str, str] = {}
        for t in ts:
            for k, v in t.logged.items():
                logged.setdefault(k, v)
        out.append(
            {
                "fault": name,
                "stop": ts[0].stop,
                "trials": len(ts),
                "ms_to_zero": [min(ms), statistics.median(ms), max(ms)] if ms else None,
                "frames_to_zero_max": max(frames) if frames else None,
                "ramp_frames": _span([t.ramp_frames for t in ts if t.ramp_frames is not None]),
                "stays_zero": all(t.stays_zero for t in ts),
                "recovered": None if ts[0].recovered is None else all(bool(t.recovered) for t in ts),
                "max_gap_periods": max(gaps) if gaps else None,
                "nonzero_frames": _span(nonzero),
                "moved_m_max": max(moved) if moved else None,
                "flood_s": _span([t.flood_s for t in ts if t.flood_s is not None]),
                "exited": sorted({v for t in ts for v in t.exited}),
                "logged": logged,
                "notes": sorted({t.note for t in ts if t.note}),
                "first_after_zero": None
                if all(t.first_after_zero is None for t in ts)
                else all(bool(t.first_after_zero) for t in ts),
            }
        )
    return out


def _stop_cell(r: dict[str, Any]) -> str:
    """The stop category, and the ramp the frames showed where the driver stopped the wheels."""
    stop = r["stop"] or "—"
    if r["ramp_frames"] is None or r["ms_to_zero"] is None:
        return stop
    low, high = r["ramp_frames"]
    return f"{stop}: ramp {low}-{high} frames" if high >= RAMP_FRAMES else f"{stop}: no ramp"


def table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| fault | stop | time to zero wheel command, ms (min/median/max) | frames | stays zero | recovery | moved "
        "| logged |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.get("first_after_zero") is not None:
            low, high = r["nonzero_frames"] or (0, 0)
            first = "zero" if r["first_after_zero"] else "NOT zero"
            zero = f"{high} non-zero frames on the wire while lost; the first one after: {first}"
        elif r["max_gap_periods"] is not None:
            zero = f"largest gap {r['max_gap_periods']:.2f} periods"
        elif r["ms_to_zero"]:
            zero = "/".join(f"{x:.0f}" for x in r["ms_to_zero"])
        elif r["nonzero_frames"] is not None:
            low, high = r["nonzero_frames"]
            zero = f"{low}-{high} non-zero frames in the window (driving: ~50 a second)"
        else:
            zero = "—"
        if r["flood_s"] is not None:
            zero += f"; the flood took {r['flood_s'][0]:.1f}-{r['flood_s'][1]:.1f} s"
        frames = "—" if r["frames_to_zero_max"] is None else f"<= {r['frames_to_zero_max']}"
        recovery = {None: "—", True: "resumes", False: "no"}[r["recovered"]]
        moved = "—" if r["moved_m_max"] is None else f"<= {r['moved_m_max'] * 1000:.0f} mm"
        logged = "; ".join(f"{k}: {v[:LOGGED_CHARS]}" for k, v in r["logged"].items()) or "—"
        notes = list(r["notes"]) + ([f"exited: {', '.join(r['exited'])}"] if r["exited"] else [])
        notes_text = f" ({'; '.join(notes)})" if notes else ""
        stays = "yes" if r["stays_zero"] else "NO"
        if (r["nonzero_frames"] is not None or r["max_gap_periods"] is not None) and r.get("first_after_zero") is None:
            stays = "—"  # a fault the driver is not to stop for
        lines.append(
            f"| {r['fault']}{notes_text} | {_stop_cell(r)} | {zero} | {frames} | {stays} | {recovery} | {moved} "
            f"| {logged.replace('|', '/')} |"
        )
    return "\n".join(lines)


def run_fault_bench(
    *,
    quick: bool = False,
    repeat: int = 1,
    json_path: str | None = None,
    keep: str | None = None,
    only: str | None = None,
    payloads: int | None = None,
) -> int:
    """Run the faults (``quick``: the CI subset), print the table, write the JSON; 1 if a stop failed
    or a process exited that the fault was not done to. ``payloads``: per topic in the bad-payload
    faults (``faults``)."""
    chosen = [f for f in faults(quick, payloads) if f.quick or not quick]
    if only:
        names = [s.strip() for s in only.split(",")]
        chosen = [f for f in faults(quick, payloads) if any(n in f.name for n in names)]
    skipped: list[str] = []
    why = link_missing() if any(f.link for f in chosen) else None
    if why is not None:
        skipped = [f.name for f in chosen if f.link]
        chosen = [f for f in chosen if not f.link]
        print(
            f"skipped: {', '.join(skipped)}: {why}; in the VM: python3 tests/vm/run_in_vm.py -- "
            ".venv/bin/wmr-hil bench faults --only 'CAN '"
        )
    with contextlib.ExitStack() as stack:
        root = Path(keep) if keep else Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="wmr-faults-")))
        root.mkdir(parents=True, exist_ok=True)
        trials = []
        for fault in chosen:
            for k in range(repeat):
                log.info("fault %s (%d of %d)", fault.name, k + 1, repeat)
                try:
                    trials.append(run_trial(root, fault, k))
                except RuntimeError as err:
                    trials.append(Trial(fault.name, None, None, False, None, None, {}, f"bench: {err}"))
    rows = summarize(trials)
    print(table(rows))
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"rows": rows, "trials": [asdict(t) for t in trials], "skipped": skipped}, f, indent=1)
    return 0 if all(r["stays_zero"] and not r["exited"] for r in rows) else 1
