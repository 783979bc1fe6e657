"""Health's counters as a person reads them: per process, every counter, the non-zero faults highlighted.

One view for the two places a user looks: the run summary (``wmr_hil.launch.summary``:
summary.json's ``health`` and ``faults``, the table ``wmr-hil demo`` prints at its end) and
``wmr-hil station`` (its line, and ``--json``).

What each counter holds, for issue 17's loud failures (docs/faults.md; each is also logged once per
episode by the process that counts it):

- ``rejected``: payloads that do not decode (every reader), commands the driver's gate refused,
  CAN feedback frames the driver refused;
- ``dropped``: frames the camera's source missed (sequence gaps), tracks the servo dropped (late,
  out of order, a step that raised), commands the driver skipped (a seq gap) or could not send;
- ``rejected_sender``: commands from a session that does not hold the servo role, CAN frames on the
  Zenoh medium from a sender that does not own their identifier;
- ``silent`` (episodes): the camera's device failing or unplugged, the servo's tracks missing, the
  driver's base silent (a bus with nobody on it among them);
- ``frozen`` (episodes): the driver's base odometry unchanged while commanded.

A lost Zenoh router counts in each process's ``silent`` (an episode, published once the router is back);
the process's level is WARN while it lasts, and it is logged once.
``received`` and ``sent`` are traffic, not faults: never highlighted.
"""

from __future__ import annotations

from typing import Any

from wmr_hil.messages import Health, HealthLevel

#: Health's counters in the order shown.
COUNTERS = ("received", "sent", "rejected", "dropped", "rejected_sender", "silent", "frozen")
#: The counters that count a fault: highlighted when non-zero.
FAULTS = ("rejected", "dropped", "rejected_sender", "silent", "frozen")
#: What marks a non-zero fault counter, or a level other than OK, in text.
MARK = "!"
_BOLD_RED, _RESET = "\x1b[1;31m", "\x1b[0m"


def health_row(health: Health) -> dict[str, Any]:
    """One process's Health as a JSON-ready dict: its level's name, every counter, its rate."""
    row: dict[str, Any] = {"level": HealthLevel(health.level).name}
    row.update({name: int(getattr(health, name)) for name in COUNTERS})
    row["rate_hz"] = float(health.rate_hz)
    return row


def faults(row: dict[str, Any]) -> dict[str, int]:
    """The non-zero fault counters of a ``health_row``, in ``FAULTS`` order."""
    return {name: int(row[name]) for name in FAULTS if row.get(name)}


def _marked(text: str, on: bool, color: bool) -> str:
    if not on:
        return text
    return f"{_BOLD_RED}{text}{MARK}{_RESET}" if color else f"{text}{MARK}"


def brief(name: str, row: dict[str, Any], *, color: bool = False) -> str:
    """``camera ERROR! 30Hz silent 1! dropped 2!``: the level, the rate, the non-zero faults only."""
    level = row["level"]
    parts = [name, _marked(level, level != HealthLevel.OK.name, color), f"{row['rate_hz']:.0f}Hz"]
    parts += [_marked(f"{counter} {value}", True, color) for counter, value in faults(row).items()]
    return " ".join(parts)


def table(rows: dict[str, dict[str, Any]], *, color: bool = False) -> list[str]:
    """An aligned table, one line per process (sorted) under a header: every counter, the non-zero
    fault counters and a level other than OK marked (``MARK``, and bold red with ``color``)."""
    if not rows:
        return []
    header = ["process", "level", *COUNTERS]
    cells = [[name, row["level"], *(str(row[c]) for c in COUNTERS)] for name, row in sorted(rows.items())]
    marks = [
        [False, row["level"] != HealthLevel.OK.name, *(c in FAULTS and bool(row[c]) for c in COUNTERS)]
        for _, row in sorted(rows.items())
    ]
    widths = [max(len(h), *(len(r[k]) for r in cells)) + 1 for k, h in enumerate(header)]  # + the mark's column
    head = " ".join(h.ljust(widths[0]) if k == 0 else (h + " ").rjust(widths[k]) for k, h in enumerate(header))
    lines = [head.rstrip()]
    for cell, mark in zip(cells, marks, strict=True):
        out = []
        for k, text in enumerate(cell):
            pad = widths[k] - len(text) - 1  # the mark's column: the digits stay aligned, marked or not
            shown = _marked(text, mark[k], color) if mark[k] else text + " "
            out.append(shown + " " * pad if k == 0 else " " * pad + shown)
        lines.append(" ".join(out).rstrip())
    return lines
