"""What the Foxglove live view costs the control path: the camera and the servo per frame, without it and with it.

Runs ``wmr-hil demo``'s processes (the built-in demo: 640x480 simulated camera at 30 frames/s, the
paper's law from 1.2 m behind the goal, to convergence) in interleaved rounds of three conditions:

- ``off``: no view;
- ``watched``: ``wmr-hil view`` and a Foxglove client (a websockets client speaking the protocol)
  subscribed to every channel, the camera's images included: the camera then publishes each 300 KB
  frame, the worst case;
- ``no image``: the view and a client subscribed to every channel but the image (the camera sends no
  frames; the annotations, paths, plots and health still flow).

From the camera's and the servo's latency logs (CLOCK_REALTIME stamps per frame, as ``bench.e2e``) it
takes per frame the camera's grab -> tracks published (detect + track + publish) and the servo's
tracks received -> command published, and frame -> CAN; from /proc each process's CPU time per frame
(the camera's includes the image it publishes after its tracks). It prints the medians per condition
and their ratio to ``off``.

    python -m bench.view_cost [ROUNDS] [--json FILE]

Figures from one noisy 2-core VM shared with other work: read the ratios as orders of magnitude.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import struct
import tempfile
import threading
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from bench.e2e import _LoggingDemo, _read_log, _sample_cpu
from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.nodes.demo import DemoSettings, demo_scenario_dict
from wmr_hil.nodes.view import CHANNELS

CONDITIONS = ("off", "watched", "no image")
#: What the client offers: foxglove-sdk 0.30 names the protocol foxglove.sdk.v1.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _client(port: int, image: bool, stop: threading.Event, counts: Counter[str]) -> None:
    """A Foxglove client: subscribe to every channel (the image only if ``image``) and count messages."""

    async def run() -> None:
        import websockets

        while not stop.is_set():
            try:
                ws = await websockets.connect(
                    f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, compression=None, proxy=None
                )
                break
            except OSError:
                await asyncio.sleep(0.2)
        else:
            return
        topics: dict[int, str] = {}
        async with ws:
            while not stop.is_set():
                try:
                    msg = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:  # the run ended and the view with it
                    return
                if isinstance(msg, str):
                    op = json.loads(msg)
                    if op["op"] == "advertise":
                        subs = []
                        for channel in op["channels"]:
                            if channel["topic"] == CHANNELS["image"].topic and not image:
                                continue
                            topics[len(topics) + 1] = channel["topic"]
                            subs.append({"id": len(topics), "channelId": channel["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    continue
                counts[topics[struct.unpack_from("<I", msg, 1)[0]]] += 1

    asyncio.run(run())


def _per_frame_us(logs: dict[str, dict[int, tuple[int, ...]]]) -> dict[str, float | None]:
    """Medians (us) of the camera's grab -> published, the servo's received -> command, frame -> CAN."""

    def median(values: list[int]) -> float | None:
        return float(np.median(values)) / 1e3 if values else None

    camera, servo, base = logs["camera"], logs["servo"], logs["base"]
    return {
        "camera_detect_publish_us": median([r[2] - r[1] for r in camera.values()]),
        "servo_step_us": median([r[2] - r[1] for r in servo.values()]),
        "frame_to_can_us": median([base[k][2] - camera[k][0] for k in camera.keys() & base.keys()]),
        "frame_to_can_p99_us": (
            float(np.percentile([base[k][2] - camera[k][0] for k in camera.keys() & base.keys()], 99)) / 1e3
            if camera.keys() & base.keys()
            else None
        ),
    }


def run_once(condition: str, folder: Path) -> dict[str, Any]:
    """One demo run under ``condition``: per-frame figures, CPU per frame, what the client received."""
    data = demo_scenario_dict()
    port = _free_port()
    data["view"] = {"port": port}
    viewed = condition != "off"
    demo = _LoggingDemo(  # bench.e2e's demo: the camera's, servo's and driver's latency logs
        scenario_from_dict(data), data, folder, DemoSettings(settle=0.0, view=viewed)
    )
    done = threading.Event()
    ticks: dict[str, tuple[int, int]] = {}
    counts: Counter[str] = Counter()
    threads = [threading.Thread(target=_sample_cpu, args=(demo, done, ticks), daemon=True)]
    if viewed:
        threads.append(threading.Thread(target=_client, args=(port, condition == "watched", done, counts), daemon=True))
    for t in threads:
        t.start()
    try:
        summary = demo.run()
    finally:
        done.set()
        for t in threads:
            t.join(10)
    logs = {
        verb: _read_log(folder / name)
        for verb, name in (
            ("camera", "camera_latency.csv"),
            ("servo", "servo_latency.csv"),
            ("base", "frame_to_can.csv"),
        )
    }
    frames = len(logs["camera"])
    stamps = sorted(logs["camera"])
    wall = (stamps[-1] - stamps[0]) * 1e-9 if len(stamps) > 1 else 1.0
    hz = os.sysconf("SC_CLK_TCK")
    cpu_us = {verb: (last - first) / hz / max(frames, 1) * 1e6 for verb, (first, last) in ticks.items()}
    return {
        "condition": condition,
        "converged": bool(summary.get("converged")),
        "frames": frames,
        "frame_rate_hz": (frames - 1) / wall if frames > 1 else 0.0,
        **_per_frame_us(logs),
        "cpu_per_frame_us": cpu_us,
        "client_messages": dict(counts),
    }


def run(rounds: int = 2) -> dict[str, Any]:
    """``rounds`` rounds of the three conditions, interleaved; medians per condition, ratios to off."""
    results: list[dict[str, Any]] = []
    load_before = os.getloadavg()[0]
    for k in range(rounds):
        for condition in CONDITIONS:
            folder = Path(tempfile.mkdtemp(prefix=f"wmr-hil-view-cost-{k}-"))
            r = run_once(condition, folder)
            print(
                f"round {k + 1} {condition:<9} camera {r['camera_detect_publish_us']:7.0f} us  "
                f"servo {r['servo_step_us']:6.0f} us  frame->CAN {r['frame_to_can_us']:7.0f} us  "
                f"CPU/frame camera {r['cpu_per_frame_us'].get('camera', 0):6.0f} us  "
                f"servo {r['cpu_per_frame_us'].get('servo', 0):6.0f} us  "
                f"view {r['cpu_per_frame_us'].get('view', 0):6.0f} us  "
                f"client got {sum(r['client_messages'].values())} msgs  converged {r['converged']}",
                flush=True,
            )
            results.append(r)
    keys = ("camera_detect_publish_us", "servo_step_us", "frame_to_can_us", "frame_to_can_p99_us")
    cpu_keys = ("camera", "servo", "base", "view")
    table: dict[str, dict[str, float]] = {}
    for condition in CONDITIONS:
        rows = [r for r in results if r["condition"] == condition]
        entry = {k: float(np.median([r[k] for r in rows if r[k] is not None])) for k in keys}
        for verb in cpu_keys:
            values = [r["cpu_per_frame_us"][verb] for r in rows if verb in r["cpu_per_frame_us"]]
            if values:
                entry[f"cpu_{verb}_us"] = float(np.median(values))
        table[condition] = entry
    print(f"\nmedians over {rounds} round(s) (load average before {load_before:.2f}); ratio to 'off' in brackets")
    names = [*keys, *(f"cpu_{v}_us" for v in cpu_keys)]
    print(f"  {'per frame':<26}" + "".join(f"{c:>20}" for c in CONDITIONS))
    for name in names:
        cells = []
        for condition in CONDITIONS:
            value = table[condition].get(name)
            base = table["off"].get(name)
            ratio = f" ({value / base:.2f}x)" if value is not None and base else ""
            cells.append(f"{value:9.0f}{ratio:>9}" if value is not None else f"{'-':>18}")
        print(f"  {name:<26}" + "".join(f"{c:>20}" for c in cells))
    return {"rounds": results, "medians": table, "load_average_before": load_before}


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.view_cost", description=__doc__.splitlines()[0])
    parser.add_argument("rounds", type=int, nargs="?", default=2, help="rounds of the three conditions")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    out = run(args.rounds)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
