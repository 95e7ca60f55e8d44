"""Record the review recording of the self_recovery mode (``self_recovery.mcap``).

PATCH never selects self-recovery in this cell (see README.md: the blocked arm already holds
its task object when PATCH triggers), so this session runs the router, the executor and the
real ``sim_self_push`` skill under the ground-truth stand-in monitor of
``tests/backend/test_executor.py`` (``TruthMonitor``: y while the obstacle is present inside
the arm's corridor, its image box as the region). The recording's ``/monitor/<arm>`` topic says
``monitor: truth``, so it is never mistaken for PATCH's output.

    python docs/results/closed_loop/review/record_self.py OUT.mcap
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[4]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "backend"))

from backend.executor import ExecutorConfig  # noqa: E402
from backend.sim_session import run_sim_session  # noqa: E402
from test_executor import TruthMonitor  # noqa: E402

from drivers.sim.episode import EpisodeConfig  # noqa: E402
from router import RouterConfig  # noqa: E402


def main(out: str) -> None:
    # the same episode as test_self_recovery_mode_end_to_end: a box on the towel's fold target
    # while the towel arm is still free
    cfg = EpisodeConfig(
        task="towel", scenario="C4", variant="box", target_arm="right", seed=4, seconds=35.0
    )
    res = run_sim_session(
        cfg,
        None,
        monitor_factory=lambda cell, pols: TruthMonitor(cell, pols),
        executor=ExecutorConfig(approve_after_s=1.0),
        router=RouterConfig(release_ticks=3),
        record=Path(out),
        jpeg_quality=60,
    )
    for e in res.events:
        print(f"{e.t:6.2f} s  {e.arm:5s}  {e.from_mode} -> {e.to_mode}  {e.reason[:90]}")
    print("success", res.success)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "self_recovery.mcap")
