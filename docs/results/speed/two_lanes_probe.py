"""Do this machine's two cores compute side by side? (issue #11: the monitor's two lanes.) One
ONNX Runtime call of the top-view backbone (256², one thread) timed alone, then the same call on
two Python threads at once (ONNX Runtime releases the GIL): on two independent cores each
thread's time a call stays the same; where they share one core's execution units (or its
memory bandwidth) it rises towards twice. Then the call beside both arms' corridor + S (Python
and OpenCV, the other lane's work in a tick): whether the geometry's GIL slows the encoder.

    python docs/results/speed/two_lanes_probe.py DATA
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

from monitor.encoders import make_monitor_encoder, preprocess_array
from monitor.geometry import CellGeometry
from patchmon.dataset import Dataset
from patchmon.recording import RecordingReader


def side_by_side(*calls: tuple) -> None:
    """Run each ``(function, args)`` on its own thread, all at once; wait for all."""
    threads = [threading.Thread(target=fn, args=args) for fn, args in calls]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def main() -> int:
    data = Path(sys.argv[1])
    rec = data / Dataset.open(data).entries("train")[0]["path"]
    reader = RecordingReader(rec)
    frames = [rf.frame for _, rf in zip(range(40), reader.frames(), strict=False)]
    top = frames[0].top
    geo = CellGeometry(reader.cell)
    enc = make_monitor_encoder("effnet")
    x = preprocess_array([top])
    for _ in range(5):
        enc.cuts(x, [enc.variant], threads=1)

    def loop(n: int, out: list) -> None:
        t = time.perf_counter()
        for _ in range(n):
            enc.cuts(x, [enc.variant], threads=1)
        out.append((time.perf_counter() - t) / n * 1e3)

    def maps(n: int, out: list) -> None:
        t = time.perf_counter()
        for k in range(n):
            f = frames[k % len(frames)]
            for arm in ("left", "right"):
                geo.self_motion(arm, f.arms[arm], f.policy[arm])
                geo.corridor(arm, f.arms[arm], f.policy[arm])
        out.append((time.perf_counter() - t) / n * 1e3)

    for _ in range(3):
        alone: list = []
        loop(40, alone)
        both: list = []
        side_by_side((loop, (40, both)), (loop, (40, both)))
        print(
            f"alone {alone[0]:.1f} ms a call; two at once {both[0]:.1f} / {both[1]:.1f} ms a "
            f"call each (× {sum(both) / 2 / alone[0]:.2f})"
        )
    for _ in range(2):
        enc_alone: list = []
        geo_alone: list = []
        loop(40, enc_alone)
        maps(40, geo_alone)
        enc_beside: list = []
        geo_beside: list = []
        side_by_side((loop, (40, enc_beside)), (maps, (60, geo_beside)))
        print(
            f"alone: backbone {enc_alone[0]:.1f} ms a call, corridor + S both arms "
            f"{geo_alone[0]:.1f} ms a tick; side by side: {enc_beside[0]:.1f} / "
            f"{geo_beside[0]:.1f} ms"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
