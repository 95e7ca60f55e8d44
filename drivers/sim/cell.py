"""The simulated cell's public names in one place (the names older callers import).

- :class:`SimCell` / :class:`SimCellConfig` (``sim_cell.py``, ``config_sim_cell.py``): the
  world as a driver, registered as ``sim``.
- :class:`EpisodeConfig`, :func:`make_policies`, :func:`run_episode` (``episode.py``): the
  scripted policies beside the world and the autopilot loop that steps them.
"""

from drivers.sim.config_sim_cell import TASK_CHOICES, SimCellConfig
from drivers.sim.episode import (
    EpisodeConfig,
    EpisodeResult,
    FrameSink,
    episode_path_name,
    make_policies,
    policy_phases,
    run_episode,
)
from drivers.sim.sim_cell import SimCell

__all__ = [
    "TASK_CHOICES",
    "EpisodeConfig",
    "EpisodeResult",
    "FrameSink",
    "SimCell",
    "SimCellConfig",
    "episode_path_name",
    "make_policies",
    "policy_phases",
    "run_episode",
]
