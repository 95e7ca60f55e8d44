"""Before/after equality of simulated episodes (a script, not a test module).

Dump every frame of an episode (images, q, tau, gripper effort, the policies' contexts with
chunk, step and samples, the ground truth) and the episode's outcome to one ``.npz``; compare
two dumps field by field, exactly. Also compares two MCAP recordings frame by frame.

Run against two source trees (e.g. an old one unpacked with ``git archive``)::

    PYTHONPATH=/tmp/old python tests/drivers/compare_episodes.py dump /tmp/old_C4.npz \
        --task both --scenario C4 --seed 3 --seconds 4 --target-arm right
    PYTHONPATH=. python tests/drivers/compare_episodes.py dump /tmp/new_C4.npz ...same...
    python tests/drivers/compare_episodes.py compare /tmp/old_C4.npz /tmp/new_C4.npz
    python tests/drivers/compare_episodes.py compare-mcap old.mcap new.mcap

Only the names every version keeps are used (``EpisodeConfig``, ``run_episode``,
``record_episode``), so the same script runs against the code before and after a refactor.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

ARMS = ("left", "right")
# outcome fields that legitimately differ between runs
VOLATILE = {"wall_seconds"}


def _flat(prefix: str, value, out: dict) -> None:
    """Flatten dataclasses / mappings / sequences / arrays into ``out[key] = ndarray``."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            _flat(f"{prefix}.{f.name}", getattr(value, f.name), out)
    elif isinstance(value, dict) or hasattr(value, "items"):
        for k in sorted(value):
            _flat(f"{prefix}.{k}", value[k], out)
    elif isinstance(value, (list, tuple)) and not all(
        isinstance(v, (int, float, bool)) for v in value
    ):
        out[f"{prefix}.#len"] = np.asarray(len(value))
        for i, v in enumerate(value):
            _flat(f"{prefix}.{i}", v, out)
    elif value is None:
        out[f"{prefix}.#none"] = np.asarray(True)
    else:
        out[prefix] = np.asarray(value)


def frame_record(frame, truth) -> dict[str, np.ndarray]:
    """Every field of one frame and its truth, flattened (``Frame`` has no truth field)."""
    out: dict[str, np.ndarray] = {}
    _flat("frame", frame, out)
    _flat("truth", truth, out)
    return out


def dump(cfg_kwargs: dict, path: Path) -> int:
    from drivers.sim.episode import EpisodeConfig, run_episode

    cfg = EpisodeConfig(**cfg_kwargs)
    records: dict[str, np.ndarray] = {}
    n = 0

    def sink(frame, truth) -> None:
        nonlocal n
        for k, v in frame_record(frame, truth).items():
            records[f"{n:05d}/{k}"] = v
        n += 1

    result = run_episode(cfg, sink)
    res: dict[str, np.ndarray] = {}
    _flat("result", {k: v for k, v in dataclasses.asdict(result).items() if k not in VOLATILE}, res)
    records.update({f"outcome/{k}": v for k, v in res.items()})
    records["n_frames"] = np.asarray(n)
    np.savez_compressed(path, **records)
    return n


def compare_dicts(a: dict, b: dict) -> list[str]:
    """Exact differences between two flattened records (key sets and values)."""
    diffs = [f"only in first: {k}" for k in sorted(set(a) - set(b))]
    diffs += [f"only in second: {k}" for k in sorted(set(b) - set(a))]
    for k in sorted(set(a) & set(b)):
        x, y = np.asarray(a[k]), np.asarray(b[k])
        if x.shape != y.shape or x.dtype.kind != y.dtype.kind:
            diffs.append(f"{k}: shape/dtype {x.shape}/{x.dtype} vs {y.shape}/{y.dtype}")
        elif not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            diffs.append(f"{k}: values differ")
    return diffs


def compare(a: Path, b: Path) -> list[str]:
    with np.load(a) as za, np.load(b) as zb:
        return compare_dicts(dict(za), dict(zb))


def compare_mcap(a: Path, b: Path) -> list[str]:
    """Two recordings, every frame (decoded images, arms, contexts), truth and extras."""
    from patchmon.recording import RecordingReader

    ra, rb = RecordingReader(a), RecordingReader(b)
    diffs = compare_dicts(_meta(ra.meta), _meta(rb.meta))
    fa, fb = list(ra.frames(strict=True)), list(rb.frames(strict=True))
    if len(fa) != len(fb):
        diffs.append(f"frame count {len(fa)} vs {len(fb)}")
    for x, y in zip(fa, fb, strict=False):
        ka, kb = frame_record(x.frame, x.truth), frame_record(y.frame, y.truth)
        _flat("extras", _drop_volatile(x.extras), ka)
        _flat("extras", _drop_volatile(y.extras), kb)
        diffs += [f"seq {x.frame.seq}: {d}" for d in compare_dicts(ka, kb)]
    return diffs


def _meta(meta: dict) -> dict:
    out: dict = {}
    _flat("meta", meta, out)
    return out


def _drop_volatile(extras: dict) -> dict:
    return {
        k: ({kk: vv for kk, vv in v.items() if kk not in VOLATILE} if isinstance(v, dict) else v)
        for k, v in extras.items()
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump")
    d.add_argument("out", type=Path)
    d.add_argument("--task", default="both")
    d.add_argument("--scenario", default="C1")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--seconds", type=float, default=4.0)
    d.add_argument("--target-arm", default=None)
    d.add_argument("--variant", default=None)
    d.add_argument("--appearance", default="train")
    d.add_argument("--no-render", action="store_true")
    d.add_argument("--cell-path", default=None, help="cell TOML (give the same file to both trees)")
    d.add_argument("--mcap", type=Path, default=None, help="also record_episode (png) here")
    for name in ("compare", "compare-mcap"):
        c = sub.add_parser(name)
        c.add_argument("a", type=Path)
        c.add_argument("b", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "dump":
        kw = dict(
            task=args.task,
            scenario=args.scenario,
            seed=args.seed,
            seconds=args.seconds,
            target_arm=args.target_arm,
            variant=args.variant,
            appearance=args.appearance,
            render=not args.no_render,
        )
        if args.cell_path:
            kw["cell_path"] = args.cell_path
        n = dump(kw, args.out)
        print(f"dumped {n} frames to {args.out}")
        if args.mcap is not None:
            from drivers.sim.dataset import record_episode
            from drivers.sim.episode import EpisodeConfig

            record_episode(EpisodeConfig(**kw), args.mcap, image_format="png")
            print(f"recorded {args.mcap}")
        return 0
    diffs = compare(args.a, args.b) if args.cmd == "compare" else compare_mcap(args.a, args.b)
    for line in diffs[:50]:
        print(line)
    if diffs:
        print(f"DIFFERENT: {len(diffs)} differences")
        return 1
    print("IDENTICAL")
    return 0


if __name__ == "__main__":
    sys.exit(main())
