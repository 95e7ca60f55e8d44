"""The monitor jobs: recalibrate, retrain and compare monitor versions from operators' labels.

Each ``run_<kind>(store, params, *, data_dir, progress, cancelled, ...)`` does one job in the
calling process and returns its JSON-ready result; :class:`backend.runtime.jobs.JobRunner`
runs them in a background process, the CLI and the feedback benchmark call them directly.
:func:`check_params` validates a job's parameters before anything starts (a
:class:`~patchmon.errors.ConfigError` saying what was wrong) and :func:`estimate_job` says what
it will cost.

Parameters (JSON):

- ``calibrate``: ``version_id`` (default the active version), ``session_ids`` (default every
  ended session), ``alpha`` (0.05), ``percentile``, ``window_ticks``, ``name``. The C1 and
  false-alarm label spans of the sessions (:func:`backend.data.labelled.clean_spans`) refit the
  thresholds (:func:`monitor.recalibrate.recalibrate`); the new checkpoint is version kind
  ``calibrated``.
- ``train``: ``version_id``, ``session_ids`` (default every session labelled clean: ended,
  recorded, at least one label and every label C1), ``mode`` (``finetune`` | ``scratch``),
  ``epochs``, ``lr``, ``base_data`` (the base D_train; default the parent version's
  ``data.base_data``, else its checkpoint's training data where that folder exists here; none:
  a fine-tune on the new sessions only, said in the result), ``threads`` (1), ``name``. Kind
  ``trained``; resumable from its work folder.
- ``compare``: ``candidate_id`` (required), ``current_id`` (default the active version),
  ``session_ids`` (default every labelled session). Both versions scored on the labelled
  windows; the comparison is the result and goes into the candidate's ``metrics.compare``. The
  scorer lives with the benchmarks (``backend.bench.score``), which the runtime does not import:
  the caller passes ``score`` and ``compare`` (the job process's CLI does).

New checkpoints go to ``data_dir/monitors/<name>.pt`` (default ``<kind>-<UTC time>``, or
``<kind>-job<id>`` for a job); the shared latent cache is ``data_dir/latent_cache``.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import math
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from backend.data.labelled import clean_spans, positive_spans
from backend.data.retrain import DEFAULT_EPOCHS, MODES, estimate, retrain, train_set
from patchmon.dataset import Dataset
from patchmon.errors import ConfigError, DatasetError, PatchmonError
from patchmon.recording import RecordingError, RecordingReader, location

log = logging.getLogger(__name__)

KINDS = ("calibrate", "train", "compare")
PARAMS: dict[str, tuple[str, ...]] = {
    "calibrate": ("version_id", "session_ids", "alpha", "percentile", "window_ticks", "name"),
    "train": (
        "version_id",
        "session_ids",
        "mode",
        "epochs",
        "lr",
        "base_data",
        "threads",
        "name",
    ),
    "compare": ("candidate_id", "current_id", "session_ids"),
}
"""The parameters each kind takes (anything else is refused)."""
MAX_EPOCHS = 1000
MAX_THREADS = 16

Progress = Callable[..., None]
"""``progress(stage, done, total, message="")``."""


class JobCancelled(PatchmonError):
    """The job's ``cancelled()`` said stop (between recordings, batches or frames)."""


# --------------------------------------------------------------------------- parameters


def _int(params: Mapping[str, Any], key: str, lo: int, hi: int) -> int | None:
    v = params.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError(f"{key} must be a whole number in [{lo}, {hi}], got {v!r}")
    return v


def _float(params: Mapping[str, Any], key: str, lo: float, hi: float) -> float | None:
    v = params.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not lo < v < hi:
        raise ConfigError(f"{key} must be a number in ({lo:g}, {hi:g}), got {v!r}")
    return float(v)


def _version(store, params: Mapping[str, Any], key: str, *, required: bool = False) -> dict:
    """The version ``params[key]`` names, else the active one."""
    from backend.data.store import NotFoundError

    vid = _int(params, key, 1, 2**53 - 1)
    if vid is None:
        if required:
            raise ConfigError(f"{key} is required: the id of a monitor version")
        active = store.active_version()
        if active is None:  # promoted for one cell only: the newest promotion of any cell
            newest = store.list_promotions(limit=1)
            active = store.get_version(newest[0]["version_id"]) if newest else None
        if active is None:
            raise ConfigError(
                f"no {key} given and no monitor version is active: promote one first "
                "(patchmon monitor promote)"
            )
        return active
    try:
        return store.get_version(vid)
    except NotFoundError:
        raise ConfigError(f"{key} {vid}: no such monitor version") from None


def _session_ids(params: Mapping[str, Any]) -> list[int] | None:
    ids = params.get("session_ids")
    if ids is None:
        return None
    if not isinstance(ids, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) and i >= 1 for i in ids
    ):
        raise ConfigError(f"session_ids must be a list of session ids, got {ids!r}")
    if not ids:
        raise ConfigError("session_ids is empty: name at least one session, or leave it out")
    return sorted(set(ids))


def check_params(store, kind: str, params: Mapping[str, Any] | None) -> dict[str, Any]:
    """``params`` checked for a ``kind`` job (unknown keys, types, ranges, the versions and
    sessions they name): the same dict, or a :class:`ConfigError` saying what is wrong."""
    if kind not in KINDS:
        raise ConfigError(f"job kind must be one of {', '.join(KINDS)}, got {kind!r}")
    params = dict(params or {})
    unknown = sorted(set(params) - set(PARAMS[kind]))
    if unknown:
        raise ConfigError(
            f"a {kind} job takes no {', '.join(unknown)}; its parameters: {', '.join(PARAMS[kind])}"
        )
    name = params.get("name")
    if name is not None and (
        not isinstance(name, str)
        or not name
        or len(name) > 100
        or not all(c.isalnum() or c in "-_." for c in name)
        or name.startswith(".")
    ):
        raise ConfigError(f"name must be a file name of letters, digits, '-', '_', '.': {name!r}")
    ids = _session_ids(params)
    if ids is not None:
        from backend.data.store import NotFoundError

        for i in ids:
            try:
                store.get_session(i)
            except NotFoundError:
                raise ConfigError(f"session_ids: no session {i}") from None
    if kind == "calibrate":
        _version(store, params, "version_id")
        _float(params, "alpha", 0.0, 1.0)
        _float(params, "percentile", 0.0, 100.0)
        _int(params, "window_ticks", 1, 10_000)
    elif kind == "train":
        _version(store, params, "version_id")
        mode = params.get("mode", "finetune")
        if mode not in MODES:
            raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        _int(params, "epochs", 1, MAX_EPOCHS)
        _float(params, "lr", 0.0, 1.0)
        _int(params, "threads", 1, MAX_THREADS)
        base = params.get("base_data")
        if base is not None:
            if not isinstance(base, str) or not base:
                raise ConfigError(f"base_data must be a dataset folder, got {base!r}")
            try:
                Dataset.open(base).paths("train", require=True)
            except DatasetError as exc:
                raise ConfigError(f"base_data: {exc}") from None
    else:
        cand = _version(store, params, "candidate_id", required=True)
        cur = _version(store, params, "current_id")
        if cand["id"] == cur["id"]:
            raise ConfigError(
                f"candidate_id and current_id are both version {cand['id']}: compare two versions"
            )
    return params


# --------------------------------------------------------------------------- helpers


def json_ready(obj: Any) -> Any:
    """``obj`` with non-finite floats as None and paths as strings (a JSON column on every
    database, PostgreSQL's included, takes it)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and callable(obj.item):  # a numpy scalar
        return json_ready(obj.item())
    return obj


def _there(recording: str) -> bool:
    """Whether a session's recording (a path or a URL) is there to read."""
    try:
        return location.exists(recording)
    except PatchmonError:  # a URL whose fsspec package is not installed: not readable here
        return False


def clean_sessions(store, session_ids: Sequence[int] | None = None) -> list[dict]:
    """The sessions labelled clean (of ``session_ids`` only): ended, with a readable local
    recording (not one uploaded to ``recordings_url``), at least one label, and every label C1
    (a false alarm on a C1 arm is still clean)."""
    labels: dict[int, list[dict]] = {}
    for lab in store.list_labels():
        labels.setdefault(lab["session_id"], []).append(lab)
    if session_ids is None:
        sessions = store.list_sessions(limit=1_000_000)
    else:
        sessions = [store.get_session(int(i)) for i in session_ids]
    out = []
    for s in sorted(sessions, key=lambda x: x["id"]):
        labs = labels.get(s["id"], [])
        if not labs or any(lab["cls"] != "C1" for lab in labs) or s["status"] == "running":
            continue
        rec = s.get("recording")
        if (
            not rec
            or s.get("recording_pruned")
            or location.is_remote(rec)
            or not Path(rec).is_file()
        ):
            continue  # a retrain's manifest names local files: an uploaded recording is not one
        out.append(s)
    return out


def _checkpoint_out(data_dir: Path, name: str) -> Path:
    """``data_dir/monitors/<name>.pt``, numbered where that file exists already."""
    d = Path(data_dir) / "monitors"
    d.mkdir(parents=True, exist_ok=True)
    out, k = d / f"{name}.pt", 2
    while out.exists():
        out, k = d / f"{name}-{k}.pt", k + 1
    return out


def _default_name(kind: str) -> str:
    return f"{kind}-{dt.datetime.now(dt.UTC).strftime('%Y%m%dT%H%M%SZ')}"


def _guarded(progress: Progress | None, cancelled: Callable[[], bool] | None) -> Progress:
    """``progress`` that first raises :class:`JobCancelled` when ``cancelled()`` says so (so a
    callee without a cancel hook stops at its next progress call)."""

    def call(stage: str, done: float, total: float, message: str = "") -> None:
        if cancelled is not None and cancelled():
            raise JobCancelled(f"cancelled during {stage} ({done:g} of {total:g})")
        if progress is not None:
            progress(stage, done, total, message)

    return call


def base_dataset(params: Mapping[str, Any], parent: Mapping[str, Any]) -> tuple[str | None, str]:
    """The base D_train of a retrain and where it came from: ``params['base_data']``, the
    parent version's ``data.base_data``, its checkpoint's training data where that folder is
    a dataset here, else None."""
    if params.get("base_data"):
        return str(params["base_data"]), "the job's base_data"
    known = (parent.get("data") or {}).get("base_data")
    if known and _is_dataset(known):
        return str(known), f"version {parent['id']}'s base data"
    try:
        from monitor.base import read_blob

        data = read_blob(Path(parent["path"])).get("extra", {}).get("train_summary", {}).get("data")
    except PatchmonError:
        data = None
    if data and _is_dataset(data):
        return str(data), f"the data version {parent['id']}'s checkpoint was trained on"
    return None, (
        f"no base D_train: version {parent['id']}'s training data"
        + (f" ({data})" if data else "")
        + " is not on this machine and no base_data was given"
    )


def _is_dataset(path: str) -> bool:
    try:
        return bool(Dataset.open(path).entries("train"))
    except PatchmonError:
        return False


def _frames(paths: Sequence[Path | str]) -> int:
    n = 0
    for p in paths:
        with contextlib.suppress(RecordingError):
            n += RecordingReader(p).n_frames
    return n


def monitor_tick_seconds(monitor: Any, recording: Path | str, n: int = 4) -> float:
    """Seconds one monitor tick takes here: ``monitor`` stepped on the first ``n + 1`` frames
    of ``recording`` (the first untimed: a warm-up)."""
    monitor.reset()
    times = []
    for k, rf in enumerate(RecordingReader(recording).frames()):
        t0 = time.perf_counter()
        monitor.step(rf.frame)
        if k:
            times.append(time.perf_counter() - t0)
        if len(times) >= n:
            break
    monitor.reset()
    if not times:
        raise ConfigError(f"{recording} has too few frames to time the monitor on")
    return sum(times) / len(times)


# --------------------------------------------------------------------------- estimate


def estimate_job(store, kind: str, params: Mapping[str, Any], *, data_dir: Path) -> dict:
    """What a job of ``kind`` with (checked) ``params`` will cost: frames, windows, sessions
    and seconds, measured on this machine (``how`` says how)."""
    data_dir = Path(data_dir)
    if kind == "train":
        parent = _version(store, params, "version_id")
        sessions = clean_sessions(store, _session_ids(params))
        base, base_note = base_dataset(params, parent)
        _train_inputs(params, sessions, base)
        tmp = Path(tempfile.mkdtemp(prefix=".estimate-", dir=_mkdir(data_dir / "jobs")))
        try:
            train_set(base, [(s["id"], s["recording"]) for s in sessions], tmp)
            est = estimate(
                tmp,
                parent=parent["path"],
                mode=params.get("mode", "finetune"),
                epochs=params.get("epochs"),
                lr=params.get("lr"),
                cache_dir=data_dir / "latent_cache",
                threads=params.get("threads") or 1,
            )
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return {**est, "sessions": len(sessions), "base_data": base, "base_note": base_note}
    from monitor import make_monitor

    if kind == "calibrate":
        version = _version(store, params, "version_id")
        spans = clean_spans(store, _session_ids(params), passing=True)
        positives = positive_spans(store, _session_ids(params))
        recordings = sorted({str(s.recording) for s in (*spans, *positives)})
        versions = [version]
        passes = 3  # the checkpoint's replay, the refit η's, the recalibrated latch's
        sessions = len({s.session_id for s in spans})
    else:
        versions = [
            _version(store, params, "current_id"),
            _version(store, params, "candidate_id", required=True),
        ]
        ids = _session_ids(params)
        labelled = {lab["session_id"] for lab in store.list_labels()}
        rows = [store.get_session(i) for i in ids] if ids else store.list_sessions(limit=1_000_000)
        recordings = [
            s["recording"]
            for s in rows
            if s["id"] in labelled and s.get("recording") and _there(s["recording"])
        ]
        passes = 1
        sessions = len(recordings)
    frames = _frames(recordings)
    seconds = 0.0
    per_tick = {}
    stride = 1
    if recordings:
        for v in versions:
            mon = make_monitor(v["monitor"], checkpoint=v["path"])
            stride = int(getattr(getattr(mon, "config", None), "stride", 1) or 1)
            per_tick[v["id"]] = monitor_tick_seconds(mon, recordings[0])
            seconds += passes * -(-frames // stride) * per_tick[v["id"]]
    return {
        "kind": kind,
        "frames": frames,
        "sessions": sessions,
        "recordings": len(recordings),
        "seconds": round(seconds, 2),
        "measured": {
            "tick_s": {str(k): float(f"{v:.3g}") for k, v in per_tick.items()},
            "how": "each version stepped on real frames of the first recording here, times its "
            f"monitor ticks (every {stride}-th frame) over {passes} pass(es)",
        },
    }


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def _train_inputs(params: Mapping[str, Any], sessions: list[dict], base: str | None) -> None:
    if not sessions and base is None:
        raise ConfigError(
            "nothing to train on: no session labelled clean (every label C1) and no base D_train "
            "(give base_data)"
        )
    if params.get("mode", "finetune") == "scratch" and base is None:
        raise ConfigError(
            "training from scratch needs the base D_train (give base_data); a fine-tune can use "
            "the new sessions alone"
        )


# --------------------------------------------------------------------------- jobs


def run_calibrate(
    store,
    params: Mapping[str, Any],
    *,
    data_dir: Path | str,
    progress: Progress | None = None,
    cancelled: Callable[[], bool] | None = None,
    work_dir: Path | str | None = None,
    resume: bool = False,
    by: int | None = None,
    name: str | None = None,
) -> dict[str, Any]:
    """Recalibrate a version on its clean spans; register the new one (kind ``calibrated``).
    Returns ``{version_id, path, n_spans, report}``."""
    from monitor.patch import PatchMonitor
    from monitor.recalibrate import RecalibrationCancelled, recalibrate

    params = check_params(store, "calibrate", params)
    parent = _version(store, params, "version_id")
    spans = clean_spans(store, _session_ids(params), passing=True)
    positives = positive_spans(store, _session_ids(params))
    if not spans:
        raise ConfigError(
            "no clean span to recalibrate from: label sessions C1 or mark false alarms in Review"
        )
    mon = PatchMonitor.from_checkpoint(Path(parent["path"]))
    kw = {k: params[k] for k in ("percentile", "window_ticks") if params.get(k) is not None}
    alpha = params.get("alpha") if params.get("alpha") is not None else 0.05
    try:
        new, report = recalibrate(
            mon,
            spans,
            alpha=alpha,
            progress=_guarded(progress, cancelled),
            cancelled=cancelled,
            positives=positives,
            **kw,
        )
    except RecalibrationCancelled as exc:
        raise JobCancelled(str(exc)) from exc
    out = _checkpoint_out(Path(data_dir), params.get("name") or name or _default_name("calibrated"))
    new.save(out)
    version = store.register_version(
        path=out,
        kind="calibrated",
        monitor=parent["monitor"],
        parent_id=parent["id"],
        data={
            "session_ids": sorted({s.session_id for s in spans if s.session_id is not None}),
            "label_ids": sorted({s.label_id for s in spans if s.label_id is not None}),
            "alpha": alpha,
            "spans": {
                src: sum(s.source == src for s in spans) for src in {s.source for s in spans}
            },
            "positive_spans": len(positives),
        },
        metrics={"calibration": json_ready(report)},
        note=f"recalibrated from version {parent['id']} on {len(spans)} clean span(s)",
        by=by,
    )
    return json_ready(
        {"version_id": version["id"], "path": str(out), "n_spans": len(spans), "report": report}
    )


def run_train(
    store,
    params: Mapping[str, Any],
    *,
    data_dir: Path | str,
    progress: Progress | None = None,
    cancelled: Callable[[], bool] | None = None,
    work_dir: Path | str | None = None,
    resume: bool = False,
    by: int | None = None,
    name: str | None = None,
) -> dict[str, Any]:
    """Retrain F_θ of a version on the base D_train plus the sessions labelled clean; register
    the new one (kind ``trained``). ``work_dir`` keeps the plan (which sessions, which base),
    the training set and the fit's per-epoch state, so ``resume`` continues where a cancel or
    a crash stopped it. Returns ``{version_id, path, sessions, base_data, notes, summary}``."""
    from monitor.training import TrainingCancelled

    params = check_params(store, "train", params)
    data_dir = Path(data_dir)
    work = Path(work_dir) if work_dir is not None else data_dir / "jobs" / _default_name("train")
    work.mkdir(parents=True, exist_ok=True)
    plan_path = work / "plan.json"
    if resume and plan_path.is_file():
        plan = json.loads(plan_path.read_text())
    else:
        parent = _version(store, params, "version_id")
        sessions = clean_sessions(store, _session_ids(params))
        base, base_note = base_dataset(params, parent)
        _train_inputs(params, sessions, base)
        mode = params.get("mode", "finetune")
        plan = {
            "parent_id": parent["id"],
            "parent_path": parent["path"],
            "monitor": parent["monitor"],
            "sessions": [[s["id"], s["recording"]] for s in sessions],
            "base_data": base,
            "base_note": base_note,
            "mode": mode,
            "epochs": params.get("epochs") or DEFAULT_EPOCHS[mode],
            "lr": params.get("lr"),
            "threads": params.get("threads") or 1,
            "name": params.get("name") or name or _default_name("trained"),
        }
        plan_path.write_text(json.dumps(plan, indent=1))
    notes = [plan["base_note"]] if plan["base_data"] is None else []
    if plan["base_data"] is None:
        notes.append(f"fine-tuned on the {len(plan['sessions'])} new session(s) only")
    info = train_set(
        plan["base_data"], [(sid, rec) for sid, rec in plan["sessions"]], work / "data"
    )
    fitted = work / "monitor.pt"
    try:
        _, summary = retrain(
            plan["parent_path"],
            work / "data",
            fitted,
            mode=plan["mode"],
            epochs=plan["epochs"],
            lr=plan["lr"],
            progress=_guarded(progress, cancelled),
            cancelled=cancelled,
            resume=resume,
            cache_dir=data_dir / "latent_cache",
            threads=plan["threads"],
        )
    except TrainingCancelled as exc:
        raise JobCancelled(str(exc)) from exc
    out = _checkpoint_out(data_dir, plan["name"])
    shutil.copyfile(fitted, out)
    version = store.register_version(
        path=out,
        kind="trained",
        monitor=plan["monitor"],
        parent_id=plan["parent_id"],
        data={
            "base_data": plan["base_data"],
            "session_ids": [sid for sid, _ in plan["sessions"]],
            "mode": plan["mode"],
            "epochs": summary["epochs"],
            "lr": summary["lr"],
            "episodes": {"base": info["n_base"], "sessions": info["n_new"]},
            "notes": notes,
        },
        metrics={"train": json_ready(_train_metrics(summary))},
        note=f"{plan['mode']} of version {plan['parent_id']} on {info['n_base']} base episode(s) "
        f"+ {info['n_new']} session(s)",
        by=by,
    )
    return json_ready(
        {
            "version_id": version["id"],
            "path": str(out),
            "sessions": [sid for sid, _ in plan["sessions"]],
            "base_data": plan["base_data"],
            "episodes": {"base": info["n_base"], "sessions": info["n_new"]},
            "notes": notes,
            "summary": summary,
        }
    )


def _train_metrics(summary: Mapping[str, Any]) -> dict[str, Any]:
    """The figures of a fit worth keeping on its version: per arm windows, epochs, the
    validation NLL before and after, η and s_η; the wall time."""
    return {
        "mode": summary.get("mode"),
        "wall_seconds": summary.get("wall_seconds"),
        "arms": {
            arm: {
                k: a.get(k) for k in ("n_train_windows", "n_val_windows", "epochs", "eta", "s_eta")
            }
            | {
                "val_nll_before": a.get("initial_val_nll"),
                "val_nll_after": a["history"][-1]["val_nll"] if a.get("history") else None,
            }
            for arm, a in summary["arms"].items()
        },
    }


def run_compare(
    store,
    params: Mapping[str, Any],
    *,
    data_dir: Path | str,
    progress: Progress | None = None,
    cancelled: Callable[[], bool] | None = None,
    work_dir: Path | str | None = None,
    resume: bool = False,
    by: int | None = None,
    name: str | None = None,
    score: Callable[..., Any] | None = None,
    compare: Callable[[Any, Any], dict] | None = None,
) -> dict[str, Any]:
    """Score the candidate and the current version on the labelled sessions with ``score``
    (``backend.bench.score.score_sessions``) and compare them with ``compare``
    (``compare_reports``); the comparison is returned and merged into the candidate's
    ``metrics.compare`` (without the per-window lists, which stay in the job's result)."""
    from monitor import make_monitor

    if score is None or compare is None:
        raise ConfigError(
            "run_compare needs score= and compare= (backend.bench.score.score_sessions and "
            "compare_reports): the runtime does not import the benchmarks"
        )
    params = check_params(store, "compare", params)
    cand = _version(store, params, "candidate_id", required=True)
    cur = _version(store, params, "current_id")
    ids = _session_ids(params)
    guard = _guarded(progress, cancelled)
    reports = {}
    for side, v in (("current", cur), ("candidate", cand)):
        mon = make_monitor(v["monitor"], checkpoint=v["path"])
        stride = int(getattr(getattr(mon, "config", None), "stride", 2) or 2)

        def tick(k: int, n: int, side: str = side, v: dict = v) -> None:
            guard(f"score {side}", k, n, f"version {v['id']}")

        reports[side] = score(
            store, mon, session_ids=ids, stride=stride, progress=tick, checkpoint=v["path"]
        )
    res = json_ready(compare(reports["current"], reports["candidate"]))
    res = {**res, "current_id": cur["id"], "candidate_id": cand["id"]}
    kept = {k: v for k, v in res.items() if k not in ("changed", "current_only", "candidate_only")}
    store.update_version(cand["id"], metrics={"compare": kept}, by=by)
    return res


RUNNERS: dict[str, Callable[..., dict[str, Any]]] = {
    "calibrate": run_calibrate,
    "train": run_train,
    "compare": run_compare,
}


__all__ = [
    "KINDS",
    "PARAMS",
    "RUNNERS",
    "JobCancelled",
    "base_dataset",
    "check_params",
    "clean_sessions",
    "estimate_job",
    "json_ready",
    "monitor_tick_seconds",
    "run_calibrate",
    "run_compare",
    "run_train",
]
