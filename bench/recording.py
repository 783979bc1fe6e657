"""A recorded camera frame's cost: bytes in the file and time to write, this tree's recorder against another revision's.

    python -m bench.recording [--before REV] [--frames N] [--rounds N] [--json out.json]

Per 640x480 mono8 frame (a gradient with seeded noise of sigma 1 grey level, as the simulated
camera renders one): ``McapRecorder.write`` of the ImageMsg payload as ``wmr-hil record`` calls it
(decode, encode for the viewer channel, the MCAP records; the zstd of a full chunk lands in the write
that fills it, hence the p99), the encoding of the image's viewer message alone (JSON+base64 before
foxglove.RawImage), and the file's bytes per frame: as written (zstd chunks) and uncompressed (the
messages' data). ``--before`` loads wmr_hil/recording/mcap_writer.py as it was at REV (``git show``)
beside the installed one; the rounds alternate which goes first, so both see the same machine. Medians.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

import wmr_hil.recording.mcap_writer as current
from bench.stats import summarize_ns
from wmr_hil.messages import ImageMsg

ROOT = Path(__file__).resolve().parents[1]
KEY = "wmr/bench/camera/cam0/image"
WIDTH, HEIGHT = 640, 480


def _module_at(rev: str) -> ModuleType:
    """wmr_hil/recording/mcap_writer.py at ``rev``, imported as a module of its own."""
    path = "wmr_hil/recording/mcap_writer.py"
    source = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:{path}"], capture_output=True, text=True, check=True
    ).stdout
    name = f"mcap_writer_at_{rev.replace('~', '_').replace('^', '_')}"
    spec = importlib.util.spec_from_loader(name, loader=None)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is made
    exec(compile(source, f"{rev}:{path}", "exec"), module.__dict__)
    return module


def frames(n: int) -> list[bytes]:
    """``n`` ImageMsg payloads: a horizontal gradient plus noise of sigma 1 (seeded)."""
    rng = np.random.default_rng(0)
    base = np.tile(np.linspace(40, 200, WIDTH), (HEIGHT, 1))
    out = []
    for k in range(n):
        pixels = np.clip(base + rng.normal(0.0, 1.0, base.shape), 0, 255).astype(np.uint8)
        stamp = 1_700_000_000_000_000_000 + k * 33_333_333
        out.append(ImageMsg(stamp, k + 1, 0, WIDTH, HEIGHT, pixels.tobytes()).encode())
    return out


def viewer_encoder(module: ModuleType) -> Callable[[Any], bytes]:
    """The image's viewer-channel encoding of ``module``: protobuf RawImage if it has one, else JSON+base64."""
    if hasattr(module, "raw_image_message"):
        return lambda msg: module.raw_image_message(msg, "cam0")
    return lambda msg: json.dumps(module.to_json(msg, "cam0"), separators=(",", ":")).encode()


def one_round(module: ModuleType, payloads: list[bytes]) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bench.mcap"
        samples = np.empty(len(payloads), dtype=np.int64)
        clock = time.perf_counter_ns
        with module.McapRecorder(path) as recorder:
            for i, payload in enumerate(payloads):
                t0 = clock()
                recorder.write(KEY, payload, 1_700_000_000_000_000_000 + i)
                samples[i] = clock() - t0
        file_bytes = path.stat().st_size
        data_bytes = sum(len(r.data) for r in module.read_messages(path))
    encode = viewer_encoder(module)
    messages = [ImageMsg.decode(p) for p in payloads]
    enc = np.empty(len(messages), dtype=np.int64)
    for i, msg in enumerate(messages):
        t0 = clock()
        encode(msg)
        enc[i] = clock() - t0
    n = len(payloads)
    return {
        "write": summarize_ns(samples),
        "viewer_encode": summarize_ns(enc),
        "file_bytes_per_frame": file_bytes / n,
        "uncompressed_bytes_per_frame": data_bytes / n,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.recording", description=__doc__.splitlines()[0])
    p.add_argument("--before", help="git revision whose mcap_writer.py to compare against")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--json", type=Path, help="write the figures here")
    args = p.parse_args(argv)
    payloads = frames(args.frames)
    variants: dict[str, ModuleType] = {"this tree": current}
    if args.before:
        variants = {f"at {args.before}": _module_at(args.before), "this tree": current}
    rounds: dict[str, list[dict[str, Any]]] = {name: [] for name in variants}
    names = list(variants)
    for r in range(args.rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            rounds[name].append(one_round(variants[name], payloads))
    result: dict[str, Any] = {}
    for name, runs in rounds.items():
        fig = {
            "write_median_us": float(np.median([x["write"]["median_us"] for x in runs])),
            "write_p99_us": float(np.median([x["write"]["p99_us"] for x in runs])),
            "viewer_encode_median_us": float(np.median([x["viewer_encode"]["median_us"] for x in runs])),
            "file_bytes_per_frame": float(np.median([x["file_bytes_per_frame"] for x in runs])),
            "uncompressed_bytes_per_frame": float(np.median([x["uncompressed_bytes_per_frame"] for x in runs])),
        }
        result[name] = fig
        print(
            f"{name:<14} write median {fig['write_median_us']:8.1f} us  p99 {fig['write_p99_us']:8.1f} us   "
            f"viewer encode median {fig['viewer_encode_median_us']:8.1f} us   "
            f"file {fig['file_bytes_per_frame'] / 1e3:7.1f} kB/frame  uncompressed "
            f"{fig['uncompressed_bytes_per_frame'] / 1e3:7.1f} kB/frame"
        )
    print(f"({args.frames} frames of {WIDTH}x{HEIGHT} mono8, medians over {args.rounds} rounds)")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
