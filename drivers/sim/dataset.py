"""Recording episodes, and building the benchmark dataset from the simulated cell.

``record_episode`` writes one episode to one MCAP file. ``build_dataset`` writes the splits the
monitor and the benchmark need, each episode a file, with a ``manifest.json``:

- ``train``  — D_train: normal (undisturbed, C1) rollouts, training appearance; fits every
  representation/dynamics model and PATCH's calibration. No labels are used from it.
- ``clean``  — D_clean: more clean rollouts, used only to set scalar baselines' operating points.
- ``eval``   — labelled evaluation episodes: C1, C2, C3 and C4 for both robot-task pairs (C3/C4
  target the left cup-to-rack arm or the right towel arm) and the rack knock-down, training
  appearance.
- ``unseen`` — the same classes under the unseen appearance (new mat, lighting, clutter shapes,
  foam-paper obstacle), never used for fitting.
- ``stress`` — only when asked for (``DatasetSizes.stress_per_class``): the cases a deployment
  meets that no other split shows — C1–C4 seen by a top camera that drifted off its
  calibration (appearance ``drift``), near misses (C2 clutter close beside an arm's path,
  variant ``near``) and C4 obstacles of new shapes and colours (variant ``object``).

Seeds are disjoint per split, so no episode appears twice. A seed that is infeasible for its
episode's scenario (``InfeasibleSeed``) is replaced by the next of :data:`SUBSTITUTE_TRIES`, and
the manifest row says so (``planned_path``, ``infeasible_seeds``).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from drivers.sim.episode import (
    EpisodeConfig,
    EpisodeResult,
    PolicyFactory,
    episode_path_name,
    run_episode,
)
from drivers.sim.scenarios import InfeasibleSeed
from drivers.sim.world import SimError
from patchmon.cell import load_cell
from patchmon.dataset import MANIFEST, MANIFEST_VERSION, episodes, load_manifest, write_manifest
from patchmon.errors import ConfigError
from patchmon.recording import RecordingWriter

log = logging.getLogger(__name__)

SPLIT_SEED_BASE = {
    "train": 100_000,
    "clean": 200_000,
    "eval": 300_000,
    "unseen": 400_000,
    "stress": 600_000,
}


def record_episode(
    cfg: EpisodeConfig,
    out: Path,
    *,
    image_format: str = "jpeg",
    progress: Callable[[int, int], None] | None = None,
    extra_meta: dict | None = None,
    policies: PolicyFactory | None = None,
) -> EpisodeResult:
    """Run one episode and write it to ``out`` (MCAP, written to ``out.part`` and renamed when
    complete). The episode config is the file's episode metadata, and ``policy`` says who acted
    (its kind and, for a learned episode, the checkpoints — ``policies``: its factory); the
    outcome (success per arm, the scenario as it played out, the policy ids) is the last
    frame's ``/episode/result`` extra and the return value."""
    cell = load_cell(cfg.cell_path)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "source": "sim",
        "episode": asdict(cfg),
        "policy": policy_meta(cfg.policy, policies),
        **(extra_meta or {}),
    }
    # atomic: written to a .part beside ``out``, renamed when complete, removed on failure
    with RecordingWriter(out, cell, meta, image_format=image_format, atomic=True) as writer:
        result = run_episode(cfg, writer.write, progress=progress, policies=policies)
        writer.write_json(
            "/episode/result",
            "patchmon.EpisodeResult",
            _result_dict(result),
            t=result.sim_seconds,
            seq=result.n_frames - 1,
        )
    return result


def policy_meta(kind: str, factory: PolicyFactory | None) -> dict:
    """A recording's or manifest's ``policy`` entry: the kind and what its factory describes."""
    return {"kind": kind, **(factory.describe() if factory is not None else {})}


def _result_dict(r: EpisodeResult) -> dict:
    return {
        "n_frames": r.n_frames,
        "sim_seconds": r.sim_seconds,
        "wall_seconds": r.wall_seconds,
        "success": r.success,
        "scenario": r.scenario,
        "policy_stats": r.policy_stats,
        "ever_in_corridor": r.ever_in_corridor,
        "policy": r.policy,
    }


@dataclass
class DatasetSizes:
    train: int = 16
    clean: int = 6
    eval_per_class: int = 6
    """Episodes per (class, target arm) for C3/C4; per class for C1/C2 (both arms run)."""
    rack: int = 4
    unseen_per_class: int = 3
    unseen_rack: int = 2
    seconds: float = 13.0
    stress_per_class: int = 0
    """Stress-split episodes per case (0: no stress split): C1, C2 and C3/C4 per target arm
    under a drifted top camera, twice as many C2 near misses, C4 ``object`` per target arm."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "seconds":
                if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
                    raise ConfigError(
                        f"dataset seconds must be a positive episode length, got {v!r}"
                    )
            elif isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(
                    f"dataset size {f.name} must be a whole number of episodes ≥ 0, got {v!r}"
                )


def plan_dataset(
    sizes: DatasetSizes, seed: int = 0, policy: str = "scripted"
) -> list[tuple[str, EpisodeConfig]]:
    """All (split, episode config) pairs of a dataset, deterministic in ``seed``; every
    episode runs the ``policy`` kind (the same worlds and disturbances for either kind)."""
    jobs: list[tuple[str, EpisodeConfig]] = []

    def add(split: str, n: int, **kw) -> None:
        base = SPLIT_SEED_BASE[split] + seed * 10_000 + sum(1 for s, _ in jobs if s == split)
        for i in range(n):
            jobs.append(
                (split, EpisodeConfig(seed=base + i, seconds=sizes.seconds, policy=policy, **kw))
            )

    add("train", sizes.train, scenario="C1")
    add("clean", sizes.clean, scenario="C1")
    for split, per, rack, app in (
        ("eval", sizes.eval_per_class, sizes.rack, "train"),
        ("unseen", sizes.unseen_per_class, sizes.unseen_rack, "unseen"),
    ):
        add(split, per, scenario="C1", appearance=app)
        add(split, per, scenario="C2", appearance=app)
        for cls in ("C3", "C4"):
            for arm in ("left", "right"):
                add(split, per, scenario=cls, target_arm=arm, appearance=app)
        add(split, rack, scenario="rack", appearance=app)
    n = sizes.stress_per_class
    if n:
        add("stress", n, scenario="C1", appearance="drift")
        add("stress", n, scenario="C2", appearance="drift")
        add("stress", 2 * n, scenario="C2", variant="near")
        for cls in ("C3", "C4"):
            for arm in ("left", "right"):
                add("stress", n, scenario=cls, target_arm=arm, appearance="drift")
        for arm in ("left", "right"):
            add("stress", n, scenario="C4", target_arm=arm, variant="object")
    return jobs


SUBSTITUTE_TRIES = 8
"""Seeds an episode tries before the build stops: its planned one, then the next ones
:data:`SUBSTITUTE_STRIDE` apart, while a seed is infeasible for the episode's scenario
(:class:`~drivers.sim.scenarios.InfeasibleSeed`: e.g. a C4 foam sheet that cannot come in
clear of the arm)."""
SUBSTITUTE_STRIDE = 1000
"""Seed step of a substitute (a split's episodes take consecutive seeds from its base)."""


def _job(args: tuple[str, dict, str, str, PolicyFactory | None]) -> dict:
    split, cfg_dict, out_dir, image_format, factory = args
    planned = EpisodeConfig(**cfg_dict)
    planned_rel = Path(split) / episode_path_name(planned)
    infeasible: list[dict] = []
    for k in range(SUBSTITUTE_TRIES):
        cfg = planned if k == 0 else replace(planned, seed=planned.seed + k * SUBSTITUTE_STRIDE)
        rel = Path(split) / episode_path_name(cfg)
        path = Path(out_dir) / rel
        try:
            result = record_episode(
                cfg, path, image_format=image_format, extra_meta={"split": split}, policies=factory
            )
        except InfeasibleSeed as exc:
            infeasible.append({"seed": cfg.seed, "why": str(exc)})
            continue
        row = {
            "path": str(rel),
            "split": split,
            "episode_id": f"{split}/{path.stem}",
            "config": asdict(cfg),
            **_result_dict(result),
            "bytes": path.stat().st_size,
        }
        if infeasible:
            log.warning("%s: seed %d instead (%s)", planned_rel, cfg.seed, infeasible[0]["why"])
            row["planned_path"] = str(planned_rel)
            row["infeasible_seeds"] = infeasible
        return row
    raise SimError(
        f"{planned_rel}: none of {SUBSTITUTE_TRIES} seeds (from {planned.seed}, every "
        f"{SUBSTITUTE_STRIDE}) is feasible for it; the last: {infeasible[-1]['why']}"
    )


def build_dataset(
    out: Path,
    sizes: DatasetSizes,
    *,
    seed: int = 0,
    workers: int = 2,
    image_format: str = "jpeg",
    progress: Callable[[dict, int, int], None] | None = None,
    resume: bool = True,
    policy: str = "scripted",
    policies: PolicyFactory | None = None,
) -> dict:
    """Write every episode of the dataset under ``out`` and its manifest. Episodes already on
    disk (from an interrupted build with the same plan) are kept unless ``resume`` is False.
    ``policy``: who acts in every episode (``learned`` needs its factory, ``policies``); a
    folder holding a dataset of another policy kind is refused, never mixed."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = plan_dataset(sizes, seed, policy)
    manifest_path = out / MANIFEST
    done: dict[str, dict] = {}
    if manifest_path.exists():
        try:
            old = json.loads(manifest_path.read_text())
            old_kind = old.get("policy", {}).get("kind", "scripted")
            if resume:
                done = {
                    e.get("planned_path", e["path"]): e  # a substitute stands for its plan
                    for e in old.get("episodes", [])
                    if (out / e["path"]).exists()
                }
        except (OSError, ValueError, KeyError, AttributeError):
            log.warning("ignoring unreadable manifest %s; rebuilding", manifest_path)
        else:
            if old_kind != policy:
                raise ConfigError(
                    f"{out} holds a dataset of the {old_kind} policy; a {policy}-policy dataset "
                    "goes into its own folder (datasets are never mixed)"
                )
    if policy != "scripted" and policies is None:
        raise ConfigError(f"a {policy}-policy dataset needs its policy factory")
    todo = []
    for split, cfg in jobs:
        rel = str(Path(split) / episode_path_name(cfg))
        if rel not in done:
            todo.append((split, asdict(cfg), str(out), image_format, policies))
    entries = list(done.values())
    t0 = time.perf_counter()

    def save() -> dict:
        m = {
            "version": MANIFEST_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "seed": seed,
            "sizes": asdict(sizes),
            "image_format": image_format,
            "policy": policy_meta(policy, policies),
            "cell": load_cell().to_dict(),
            "splits": {
                s: n
                for s in SPLIT_SEED_BASE
                if (n := sum(1 for e in entries if e["split"] == s)) or s != "stress"
            },
            "episodes": sorted(entries, key=lambda e: e["path"]),
            "build_seconds": time.perf_counter() - t0,
        }
        write_manifest(out, m)
        return m

    n_total = len(jobs)
    if workers <= 1:
        for k, job in enumerate(todo):
            entries.append(_job(job))
            if progress:
                progress(entries[-1], len(done) + k + 1, n_total)
            if k % 5 == 0:
                save()
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(_job, job) for job in todo]
            for k, fut in enumerate(as_completed(futures)):
                entries.append(fut.result())
                if progress:
                    progress(entries[-1], len(done) + k + 1, n_total)
                if k % 5 == 0:
                    save()
    return save()


__all__ = [
    "DatasetSizes",
    "MANIFEST",
    "MANIFEST_VERSION",
    "build_dataset",
    "episodes",
    "load_manifest",
    "plan_dataset",
    "policy_meta",
    "record_episode",
]
