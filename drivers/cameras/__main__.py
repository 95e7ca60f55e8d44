"""Check a cell's cameras before a run: ``python -m drivers.cameras CELL.toml [--seconds 3]``.

Opens every camera the cell TOML names a ``source`` for, reads them at the cell's rate for a
few seconds the way the control loop would, and prints per camera how many ticks had an
image, the image rate, the size delivered and the last problem. Exit code 0 when every camera
delivered an image on at least 90 % of the ticks, 1 otherwise, 2 for a configuration or
device error (printed as one line).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from drivers.cameras.config_cameras import CamerasConfig
from drivers.cameras.rig import CameraRig, CameraSet
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.errors import PatchmonError


def check(
    cfg: CamerasConfig, seconds: float, rate_hz: float, *, clock: Clock = SYSTEM_CLOCK
) -> tuple[list[str], bool]:
    """Read the rig for ``seconds`` at ``rate_hz`` (on ``clock``); one report line per camera,
    and whether every camera delivered on at least 90 % of the ticks."""
    sets: list[CameraSet] = []
    period = 1.0 / rate_hz
    with CameraRig(cfg, clock=clock) as rig:
        t_next = clock.monotonic()
        end = t_next + seconds
        while clock.monotonic() < end:
            sets.append(rig.read())
            t_next += period
            clock.sleep(max(0.0, t_next - clock.monotonic()))
    lines, good = [], True
    for name, src in cfg.sources.items():
        got = [r for r in sets if r.images[name] is not None]
        stamps = sorted({r.stamps[name] for r in got})
        fps = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
        problems = [r.problems[name] for r in sets if name in r.problems]
        share = len(got) / max(1, len(sets))
        good &= share >= 0.9
        line = (
            f"{name:<12} {src.describe()}: image on {len(got)}/{len(sets)} ticks, "
            f"{fps:.1f} images/s, {src.width}x{src.height}"
        )
        if problems:
            line += f"; last problem: {problems[-1]}"
        lines.append(line)
    return lines, good


def main(argv: list[str] | None = None, *, clock: Clock = SYSTEM_CLOCK) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m drivers.cameras", description=__doc__.split("\n")[0]
    )
    ap.add_argument("cell", type=Path, help="the cell TOML whose [cameras.*] tables name sources")
    ap.add_argument("--seconds", type=float, default=3.0, help="how long to read (default 3)")
    ap.add_argument("--rate", type=float, default=30.0, help="reads per second (default 30)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    try:
        cfg = CamerasConfig.from_cell_toml(args.cell)
        if cfg is None:
            print(
                f"error: {args.cell} names no camera sources (add `source = ...` to each "
                "[cameras.<name>] table)",
                file=sys.stderr,
            )
            return 2
        lines, good = check(cfg, args.seconds, args.rate, clock=clock)
    except PatchmonError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
