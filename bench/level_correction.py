"""What the effective-pitch correction of item 3 (docs/mount.md E4) is worth in the loop: docs/mount.md's
table "What the correction is worth in the loop".

The sweep's cases through ``bench.mount_sweep.mount_cases`` (polar_fov, its six targets, the ``report``
seeds): the believed principal point ``cy`` px off, uncorrected and with [mount] pitch set to the
effective pitch cy / fy that ``wmr-hil calibrate --check-level`` measures (here exact); and a roll the
servo does not know. One process (``--jobs`` 1): the machine is shared.

    .venv/bin/python -m bench.level_correction cy --cy 2,0.5 [--condition ideal] [--mount centred] [--n 6]
    .venv/bin/python -m bench.level_correction roll --roll 0.05,0.2,0.5
"""

from __future__ import annotations

import argparse
import math

from bench.mount_sweep import CENTRED, HEADER, REALISTIC, _run, mount_cases
from wmr_hil.closed_loop import sweep

#: The sweep camera's focal length (px): ``mount_cases`` runs ``fx600``.
FY = 600.0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", choices=("cy", "roll"))
    p.add_argument("--cy", default="2,0.5", help="believed cy errors, px")
    p.add_argument("--roll", default="0.05,0.2,0.5", help="true rolls the servo does not know, deg")
    p.add_argument("--condition", default="ideal")
    p.add_argument("--mount", choices=("centred", "realistic"), default="centred")
    p.add_argument("--n", type=int, default=6)
    args = p.parse_args(argv)
    base = CENTRED if args.mount == "centred" else REALISTIC
    common = {"laws": ["polar_fov"], "targets": list(sweep.TARGETS), "conditions": [args.condition], "n": args.n}
    print(HEADER)
    if args.table == "cy":
        _run(f"{args.condition}, {args.mount}: true cy", mount_cases(base, base, 0.0, **common))
        for cy in (float(v) for v in args.cy.split(",")):
            _run(f"{args.condition}, {args.mount}: cy {cy:g} px off", mount_cases(base, base, cy, **common))
            corrected = {**base, "pitch": base["pitch"] + math.degrees(cy / FY)}
            _run(
                f"{args.condition}, {args.mount}: cy {cy:g} px off, pitch + cy/fy",
                mount_cases(corrected, base, cy, **common),
            )
        return 0
    for roll in (float(v) for v in args.roll.split(",")):
        true = {**base, "roll": base["roll"] + roll}
        _run(f"{args.condition}, {args.mount}: roll {roll:g} deg unknown", mount_cases(base, true, 0.0, **common))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
