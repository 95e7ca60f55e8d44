"""``patchmon bench offline``: the action-corridor trigger benchmark (docs/benchmark.md), Table 1.

One run, from a dataset built by ``patchmon sim dataset``:

1. **Features** (:class:`~monitor.features.FeatureStore`): every recording of D_train, D_clean
   and the scored splits is read once; both encoders' latents (one shared backbone pass), each
   arm's corridor P_t and self-motion S_t, states, chunks and sampled-chunk endpoints are
   cached under ``<data>/.bench_cache`` (parallel worker processes). Every method reads them.
2. **Fit** on D_train only: PATCH's latent dynamics per arm for the default and the shallow
   encoder (two processes) with their residual calibration; the persistence-model calibration
   of the innovation-only rows; the baselines' models. D_clean sets the operating points of
   the clean-calibrated baselines only. Fitted PATCH models are kept in ``OUT/models`` and
   reused by a later run on the same dataset and settings (``refit=True`` re-trains).
3. **Freeze**: every method's operating point is frozen and snapshotted
   (:class:`~backend.bench.metrics.FrozenThresholds`) before the first window is scored; the
   worker processes report the operating point they scored with, and it is checked against
   the snapshot after scoring (``ThresholdsChanged`` otherwise).
4. **Score**: every method runs causally over every episode of a split, from its first tick;
   windows are drawn by the protocol's rules (:mod:`backend.bench.windows`), balanced
   8 × ``n_per_subset`` for each of the ten seeds — the same windows for every method — and
   summarised as mean ± std (:mod:`backend.bench.metrics`). With ``truth="labels"`` the
   scored splits' per-tick truth comes from the dataset's ``labels.json`` (a dashboard export)
   instead of the recordings' simulator truth, so a rig's recordings can be scored.

Outputs: ``OUT/table1.md`` / ``table1.csv`` (split ``eval``), ``OUT/table1_unseen.md`` /
``.csv``, ``OUT/table1[_unseen]_variants.md`` (trigger rate per class, task and obstacle
variant, every method), ``OUT/windows/<split>_<method>.csv`` (one row per seed and window,
with the source episode id), ``OUT/evidence_trace_C2_C4.png`` (one rollout where the
disturbance is first outside the corridor and then inside it) and ``OUT/run.json`` (timings,
candidates, flags, fitted operating points).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import pickle
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from backend.bench.metrics import (
    FrozenThresholds,
    class_rates,
    format_table,
    format_variant_table,
    summarize,
    variant_rates,
    write_csv,
)
from backend.bench.speed import reference_ms
from backend.bench.windows import SEEDS, candidate_windows, decisions, sample_balanced
from backend.data.labelled import LabelError, labels_to_ticks
from monitor.base import Monitor, run_features_together
from monitor.baselines import BASELINES, RNDConfig
from monitor.dynamics import DynamicsConfig
from monitor.encoders import make_monitor_encoder
from monitor.equations import calibrate, innovation
from monitor.features import BENCH_ENCODERS, FeatureStore, spawn_context
from monitor.patch import PatchConfig, PatchMonitor, PredictionMemo, fit_patch
from monitor.replay import evidence_trace, replay
from monitor.training import TrainingConfig, split_episodes
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS
from patchmon.dataset import Dataset
from patchmon.errors import DatasetError
from patchmon.recording import RecordingReader
from patchmon.settings import DEFAULTS, get_settings

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]

# (key, row name, clean calib.) — names say which encoder each row really uses
METHODS: dict[str, tuple[str, bool]] = {
    "pca-kmeans": ("PCA-kmeans", True),
    "rnd-a": ("RND-A", True),
    "fiper": ("FIPER-style", True),
    "li": ("EffNet-Latent Innovation", False),
    "patch": ("PATCH (full)", False),
    "li-corridor": ("+ Projected Corridor", False),
    "ld-shallow": ("EffNet-shallow-Latent Dynamics + Corridor", False),
    "ld": ("EffNet-Latent Dynamics + Corridor", False),
    "patch-memory": ("PATCH (belief memory fill)", False),
    "patch-no-region": ("PATCH without the rise, release and stall refinements", False),
}
MAIN_BLOCK = ("pca-kmeans", "rnd-a", "fiper", "li", "patch")
ABLATION_BLOCK = (
    "li",
    "li-corridor",
    "ld-shallow",
    "ld",
    "patch",
    "patch-memory",
    "patch-no-region",
)

# the PATCH-family rows: (encoder, PatchConfig changes, calibration source)
# no self-motion filtering, no temporal accumulation (EMA, latch): a tick alarms when ρ_t ≥ ρ_on.
# The belief memory (eq. 6) stays: it is what the predictor is conditioned on (eq. 2).
_NO_PERSIST = {"use_self_motion": False, "use_latch": False, "lam": 0.0}
# the full monitor's latch and belief rules named in the row, so that the row is PATCH (full)
# whatever a checkpoint's stored config says of them
_REGION_RULES = {
    "latch": {"rise_hold": True, "release_region": True},
    "settle_rising": True,
    "sigma_hides": 1.5,
}
PATCH_ROWS: dict[str, tuple[str, dict, str]] = {
    "li": ("effnet", {"use_dynamics": False, "use_corridor": False, **_NO_PERSIST}, "persist"),
    "li-corridor": ("effnet", {"use_dynamics": False, **_NO_PERSIST}, "persist"),
    "ld-shallow": ("effnet-shallow", dict(_NO_PERSIST), "model"),
    "ld": ("effnet", dict(_NO_PERSIST), "model"),
    "patch": ("effnet", dict(_REGION_RULES), "model"),
    "patch-memory": ("effnet", {**_REGION_RULES, "belief_fill": "memory"}, "model"),
    # PATCH without the refinements of the rise (rise hysteresis, re-settling while a rise is
    # counted, the uncertain-prediction hold), of the release
    # (release on the latched region) and of the stall (the fitted effort
    # gate: a fixed 12 N·m); docs/benchmark.md names each
    "patch-no-region": (
        "effnet",
        {
            "latch": {
                "rise_hold": False,
                "release_region": False,
                "effort_gate": 12.0,
            },
            "settle_rising": False,
            "sigma_hides": 0.0,
        },
        "model",
    ),
}


@dataclass
class OfflineConfig:
    splits: tuple[str, ...] = ("eval", "unseen")
    methods: tuple[str, ...] = tuple(METHODS)
    seeds: tuple[int, ...] = SEEDS
    n_per_subset: int = 50
    workers: int = 2
    epochs: int = 2
    dynamics: DynamicsConfig = field(default_factory=lambda: TrainingConfig().dynamics)
    refit: bool = False
    trace: bool = True
    cache_dir: Path | None = None
    baseline_epochs: int | None = None
    """Override the RND epochs of the baselines (tests use 1)."""
    truth: str = "sim"
    """Where the scored splits' per-tick truth comes from: ``sim`` (the recordings' simulator
    truth) or ``labels`` (the dataset's ``labels.json``, an export of the dashboard's labels)."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cache_dir"] = str(self.cache_dir) if self.cache_dir else None
        return d


# --------------------------------------------------------------------------- fitting


def _fit_patch_job(args: tuple) -> tuple[str, str, dict]:
    data_dir, out, encoder, dyn_dict, epochs, cache_dir = args
    training = TrainingConfig(
        dynamics=DynamicsConfig.from_dict(dyn_dict), epochs=epochs, stride=DEFAULTS.monitor_stride
    )
    _, summary = fit_patch(
        Path(data_dir),
        Path(out),
        config=PatchConfig(encoder=encoder),
        training=training,
        cache_dir=Path(cache_dir),
        progress=False,
        threads=1,
    )
    return encoder, out, summary


def _identity(manifest: dict, encoder: str, cfg: OfflineConfig) -> dict:
    return {
        "dataset_created": manifest.get("created"),
        "dataset_seed": manifest.get("seed"),
        "encoder": encoder,
        "dynamics": cfg.dynamics.to_dict(),
        "epochs": cfg.epochs,
        "wrist_size": get_settings().wrist_size,
        # a model fitted without the stall gate calibrated on D_train is fitted again
        "effort_gate_margin": PatchConfig().effort_gate_margin,
    }


def fit_patch_models(
    data_dir: Path,
    out_dir: Path,
    manifest: dict,
    cfg: OfflineConfig,
    cache_dir: Path,
    encoders: list[str],
    progress: Progress | None = None,
) -> dict[str, Path]:
    """Train (or reuse) one PATCH checkpoint per encoder; two encoders train in parallel."""
    paths = {e: out_dir / "models" / f"patch_{e}.pt" for e in encoders}
    todo = []
    for enc, p in paths.items():
        if p.is_file() and not cfg.refit:
            try:
                extra = PatchMonitor.from_checkpoint(p).extra
                if extra.get("bench_identity") == _identity(manifest, enc, cfg):
                    log.info("reusing %s", p)
                    continue
            except Exception as exc:  # unreadable: train again
                log.warning("%s unusable (%s); re-training", p, exc)
        todo.append(enc)
    if progress:
        progress("fit PATCH models", 0, len(todo))
    jobs = [
        (str(data_dir), str(paths[e]), e, cfg.dynamics.to_dict(), cfg.epochs, str(cache_dir))
        for e in todo
    ]
    results = []
    if cfg.workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(
            max_workers=min(cfg.workers, len(jobs)), mp_context=spawn_context()
        ) as pool:
            futs = [pool.submit(_fit_patch_job, j) for j in jobs]
            for k, f in enumerate(as_completed(futs), start=1):
                results.append(f.result())
                if progress:
                    progress("fit PATCH models", k, len(jobs))
    else:  # fit_patch restores the caller's torch thread count itself
        for k, j in enumerate(jobs, start=1):
            results.append(_fit_patch_job(j))
            if progress:
                progress("fit PATCH models", k, len(jobs))
    for enc, out, _summary in results:
        mon = PatchMonitor.from_checkpoint(Path(out))
        extra = dict(mon.extra)
        extra["bench_identity"] = _identity(manifest, enc, cfg)
        mon.save(Path(out), extra=extra)
    return paths


def persistence_calibration(
    train_eps: list, encoder: str = "effnet", percentile: float = 99.5, seed: int = 0
) -> tuple[float, float]:
    """(η, s_η) of the persistence model ``μ_t = z_{t-1}``, ``σ = 1`` on D_train: η from the
    training episodes, s_η from the held-out validation episodes (the same split rule as the
    dynamics training)."""
    names = [e.source for e in train_eps]
    tr, va = split_episodes(sorted(names), 0.1, seed)
    by = {e.source: e for e in train_eps}

    def resid(ep) -> np.ndarray:
        z = np.asarray(ep.latents[encoder].z_top, np.float32)
        ok = ep.valid[1:] & ep.valid[:-1]
        return innovation(z[1:][ok], z[:-1][ok], dtype=np.float32)  # eq. 3 with σ = 1

    r_tr = np.concatenate([resid(by[n]) for n in tr])
    r_va = np.concatenate([resid(by[n]) for n in (va or tr)])
    return calibrate(r_tr, r_va, percentile=percentile)


# --------------------------------------------------------------------------- methods


@dataclass
class PatchRecipe:
    """How a scoring process rebuilds one PATCH-family row (a :class:`PatchMonitor` named by
    the row's key)."""

    key: str
    checkpoint: str
    changes: dict
    calibration: dict[str, tuple[float, float]] | None = None
    rho_on: float | None = None
    """The alarm threshold on ρ_t of a row without latch (set from D_train; None: PATCH's)."""

    def build(self, *, freeze: bool = True) -> PatchMonitor:
        mon = PatchMonitor.from_checkpoint(Path(self.checkpoint), name=self.key, **self.changes)
        if self.calibration:
            for arm, (eta, s) in self.calibration.items():
                mon.set_calibration(arm, eta, s)
        if self.rho_on is not None:
            latch = replace(
                mon.config.latch,
                rho_on=float(self.rho_on),
                rho_off=min(mon.config.latch.rho_off, 0.5 * float(self.rho_on)),
            )
            mon = mon.with_config(latch=latch)
        if freeze:
            mon.freeze()
        return mon


_SCORER: dict[str, Any] = {}


def _scorer_init(store_args: tuple, recipes: list, baselines: bytes, freeze: bool = True) -> None:
    torch.set_num_threads(1)
    cache_dir, cell_dict, encoders, stride = store_args
    _SCORER["store"] = FeatureStore(
        cache_dir, CellConfig.from_dict(cell_dict), encoders, stride=stride
    )
    methods: dict[str, Monitor] = {r.key: r.build(freeze=freeze) for r in recipes}
    # the rows of one checkpoint share F_θ's outputs where their inputs agree (bit for bit)
    memo = PredictionMemo()
    for r in recipes:
        m = methods[r.key]
        if isinstance(m, PatchMonitor) and m.config.use_dynamics:
            m.memo, m.memo_scope = memo, r.checkpoint
    if baselines:
        methods.update(pickle.loads(baselines))
    _SCORER["methods"] = methods
    _SCORER["memo"] = memo


def _score_job(path: str) -> tuple[str, dict, dict, dict]:
    ep = _SCORER["store"].load(Path(path))
    memo: PredictionMemo = _SCORER["memo"]
    memo.clear()
    methods: dict[str, Monitor] = _SCORER["methods"]
    # in lockstep: the rows of one checkpoint meet in the memo within each tick
    res = run_features_together(list(methods.values()), ep)
    out = dict(zip(methods, res, strict=True))
    ops = {key: m.operating_point() for key, m in methods.items()}
    memo.clear()
    truth = {arm: ep.truth(arm) for arm in ARMS}
    return path, out, truth, ops


RHO_PERCENTILE = 99.5
"""Percentile of D_train ρ_t that sets an unlatched ablation row's alarm threshold."""


def _rho_job(path: str) -> dict[str, np.ndarray]:
    ep = _SCORER["store"].load(Path(path))
    methods: dict[str, Monitor] = _SCORER["methods"]
    memo: PredictionMemo = _SCORER["memo"]
    memo.clear()
    out = {}
    for k, res in zip(methods, run_features_together(list(methods.values()), ep), strict=True):
        out[k] = np.concatenate([s[ep.valid] for _, s in res.values()])
    memo.clear()
    return out


def _baseline_job(key: str, train: list[str], clean: list[str], epochs: int | None) -> tuple:
    """Fit one scalar baseline on D_train / D_clean in a scoring process (one torch thread)."""
    store = _SCORER["store"]
    m = BASELINES[key]()
    if epochs is not None and isinstance(getattr(m, "cfg", None), RNDConfig):
        m.cfg = replace(m.cfg, epochs=epochs)
    tr = [store.load(Path(p)) for p in train]
    cl = [store.load(Path(p)) for p in clean]
    fitted = m.fit_features(tr, cl, store.cell)
    return key, m, fitted


BASELINE_ORDER = ("rnd-a", "fiper", "pca-kmeans")
"""Submission order of the baseline fits: the longest first (RND-A ≈ 95 s, FIPER-style 35 s,
PCA-kmeans 10 s on this CPU), so the per-episode ρ_t jobs fill the other process meanwhile."""


def _fit_on_train(
    recipes: list,
    baseline_keys: list[str],
    train: list[str],
    clean: list[str],
    store_args: tuple,
    *,
    workers: int,
    baseline_epochs: int | None,
    progress: Progress | None,
) -> tuple[dict, dict]:
    """The fits that read only D_train / D_clean features, in one pool of processes: each
    baseline's fit is one job, and ``recipes``' ρ_t over every valid D_train tick (both arms,
    rows unfrozen) one job per episode. Returns ``({key: ρ_t}, {key: (baseline, fitted)})``."""
    order = sorted(
        baseline_keys,
        key=lambda k: BASELINE_ORDER.index(k) if k in BASELINE_ORDER else len(BASELINE_ORDER),
    )
    rho_paths = train if recipes else []
    rhos: dict[str, list] = {r.key: [] for r in recipes}
    fits: dict[str, tuple] = {}
    n = len(order) + len(rho_paths)
    what = "fit baselines and ablation thresholds"
    if progress:
        progress(what, 0, n)

    def add(res) -> None:
        if isinstance(res, tuple):
            key, m, fitted = res
            fits[key] = (m, fitted)
        else:
            for k, v in res.items():
                rhos[k].append(v[np.isfinite(v)])

    jobs = [(_baseline_job, (k, train, clean, baseline_epochs)) for k in order]
    jobs += [(_rho_job, (p,)) for p in rho_paths]
    if workers > 1 and n > 1:
        with ProcessPoolExecutor(
            max_workers=min(workers, n),
            mp_context=spawn_context(),
            initializer=_scorer_init,
            initargs=(store_args, recipes, b"", False),
        ) as pool:
            done = as_completed([pool.submit(fn, *args) for fn, args in jobs])
            for k, f in enumerate(done, 1):
                add(f.result())
                if progress:
                    progress(what, k, n)
    else:
        threads = torch.get_num_threads()
        try:
            _scorer_init(store_args, recipes, b"", False)
            for k, (fn, args) in enumerate(jobs, 1):
                add(fn(*args))
                if progress:
                    progress(what, k, n)
        finally:
            torch.set_num_threads(threads)
            _SCORER.clear()
    return {k: np.concatenate(v) for k, v in rhos.items()}, fits


# --------------------------------------------------------------------------- the run


def run_offline(
    data_dir: Path,
    out_dir: Path,
    cfg: OfflineConfig | None = None,
    *,
    progress: Progress | None = None,
) -> dict:
    """The whole benchmark; returns a summary (tables, timings, candidates, flags)."""
    cfg = cfg or OfflineConfig()
    unknown = set(cfg.methods) - set(METHODS)
    if unknown:
        raise DatasetError(f"unknown methods {sorted(unknown)}; choose from {list(METHODS)}")
    if cfg.truth not in TRUTHS:
        raise DatasetError(f"truth must be one of {TRUTHS}, got {cfg.truth!r}")
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset = Dataset.open(data_dir)
    manifest = dataset.manifest
    cell = dataset.cell
    split_eps = {s: dataset.entries(s) for s in ("train", "clean", *cfg.splits)}
    for s in ("train", *cfg.splits):
        if not split_eps[s]:
            raise DatasetError(f"{data_dir} has no episode in split {s!r}")
    labels = dataset_labels(data_dir, manifest) if cfg.truth == "labels" else None
    needs_clean = any(METHODS[m][1] for m in cfg.methods)
    if needs_clean and not split_eps["clean"]:
        raise DatasetError(f"{data_dir} has no D_clean episode; the clean-calibrated rows need one")
    cache_dir = Path(cfg.cache_dir) if cfg.cache_dir else data_dir / ".bench_cache"
    stride = DEFAULTS.monitor_stride
    store = FeatureStore(cache_dir, cell, BENCH_ENCODERS, stride=stride)
    store_args = (str(cache_dir), cell.to_dict(), BENCH_ENCODERS, stride)
    reference = _MachineReference(data_dir / split_eps["train"][0]["path"])

    # 1. features of every episode any method reads
    paths = {s: [data_dir / e["path"] for e in v] for s, v in split_eps.items()}
    every = [p for s in paths for p in paths[s]]
    # what was encoded now, in this process or its workers (store.computed counts only here)
    n_computed = store.ensure(every, workers=cfg.workers, progress=progress)
    timings["features"] = time.perf_counter() - t0

    # 2. fit on D_train (+ D_clean operating points)
    t1 = time.perf_counter()
    patch_keys = [m for m in cfg.methods if m in PATCH_ROWS]
    model_encs = sorted({PATCH_ROWS[m][0] for m in patch_keys if PATCH_ROWS[m][2] == "model"})
    if any(PATCH_ROWS[m][2] == "persist" for m in patch_keys):
        model_encs = sorted(set(model_encs) | {"effnet"})  # the persistence rows reuse its shell
    ckpts = fit_patch_models(data_dir, out_dir, manifest, cfg, cache_dir, model_encs, progress)
    timings["fit_patch"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    fitted: dict[str, Any] = {}
    recipes = []
    persist = None
    for key in patch_keys:
        enc, changes, cal = PATCH_ROWS[key]
        calib = None
        if cal == "persist":
            if persist is None:
                persist = persistence_calibration([store.load(p) for p in paths["train"]])
            calib = {a: persist for a in ARMS}
        recipes.append(PatchRecipe(key, str(ckpts[enc]), changes, calib))
    # rows without the latch alarm on ρ_t ≥ their own D_train operating point: the
    # RHO_PERCENTILE of their ρ_t over every D_train tick (ρ_on = 0.2 was set for the latch)
    unlatched = [r for r in recipes if r.changes.get("use_latch") is False]
    baseline_keys = [k for k in cfg.methods if k in BASELINES]
    rhos, fits = _fit_on_train(
        unlatched,
        baseline_keys,
        [str(p) for p in paths["train"]],
        [str(p) for p in paths["clean"]],
        store_args,
        workers=cfg.workers,
        baseline_epochs=cfg.baseline_epochs,
        progress=progress,
    )
    for r in unlatched:
        r.rho_on = max(float(np.percentile(rhos[r.key], RHO_PERCENTILE)), 1e-3)
    baselines = {}
    for key in baseline_keys:  # in the methods' order
        baselines[key], fitted[key] = fits[key]
    timings["fit_baselines_rho_on"] = time.perf_counter() - t1

    # 3. freeze, snapshot the operating points
    methods_main = {r.key: r.build() for r in recipes}
    for m in baselines.values():
        m.freeze()
    methods_main.update(baselines)
    guards = {k: FrozenThresholds.capture(m.operating_point()) for k, m in methods_main.items()}
    for k, r in zip(patch_keys, recipes, strict=True):
        fitted[k] = {"checkpoint": r.checkpoint, **methods_main[k].operating_point()}
        if r.rho_on is not None:
            fitted[k]["rho_on_from_train"] = r.rho_on
    blob = pickle.dumps(baselines)

    # 4. score each split, in one pool of scoring processes (each builds the methods once)
    pool = None
    if cfg.workers > 1 and sum(len(split_eps[x]) for x in cfg.splits) > 1:
        pool = ProcessPoolExecutor(
            max_workers=cfg.workers,
            mp_context=spawn_context(),
            initializer=_scorer_init,
            initargs=(store_args, recipes, blob),
        )
    else:
        _scorer_init(store_args, recipes, blob)
    results: dict[str, Any] = {}
    trace_job = None
    try:
        # the trace figure (its episode is picked from the ground truth alone) is drawn in the
        # pool beside the scoring, queued first; every split's episodes are queued at once
        # (longest first), so the pool never idles while this process draws a split's tables
        if cfg.trace and "patch" in patch_keys and "eval" in cfg.splits:
            pick = _trace_pick(store, split_eps["eval"], data_dir)
            if pick is not None:
                eid, arm, path = pick
                args = (path, ckpts["effnet"], arm, out_dir)
                trace_job = (eid, arm, pool.submit(draw_trace, *args) if pool else args)
        queued = {split: _submit_split(split_eps[split], data_dir, pool) for split in cfg.splits}
        t1 = time.perf_counter()
        for split in cfg.splits:
            eps = split_eps[split]
            truth, ys, scores = _collect_split(split, queued[split], guards, progress)
            for key, m in methods_main.items():
                guards[key].check(m.operating_point())
            timings[f"score_{split}"] = time.perf_counter() - t1
            meta = _split_meta(eps)
            if labels is not None:
                truth = label_truth(eps, data_dir, labels, stride)
            results[split] = _tables(split, truth, meta, ys, scores, cfg, out_dir)
            t1 = time.perf_counter()
        if trace_job is not None:
            t1 = time.perf_counter()
            eid, arm, job = trace_job
            figure = job.result() if pool else draw_trace(*job)
            results["trace"] = {"episode_id": eid, "arm": arm, "figure": str(figure)}
            timings["trace"] = time.perf_counter() - t1  # what was left once scoring ended
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    timings["total"] = time.perf_counter() - t0
    summary = {
        "machine_reference_ms": reference.both(),
        "config": cfg.to_dict(),
        "wrist_size": get_settings().wrist_size,
        "data": str(data_dir),
        "dataset": {k: manifest.get(k) for k in ("created", "seed", "sizes", "policy")},
        "timings_s": timings,
        "fitted": fitted,
        "splits": {
            s: {k: v for k, v in r.items() if k != "table"}
            for s, r in results.items()
            if s != "trace"
        },
        "trace": results.get("trace"),
        "features_computed": n_computed,
    }
    (out_dir / "run.json").write_text(json.dumps(summary, indent=1, default=_json))
    summary["tables"] = {s: r["table"] for s, r in results.items() if s != "trace"}
    return summary


class _MachineReference:
    """:func:`backend.bench.speed.reference_ms` (one top view encoded alone, one thread) on the
    first frame of ``recording``, timed when built and again by :meth:`both`: how fast the
    machine was while the benchmark ran (its time moves with it; docs/BENCHMARKS.md). A
    recording or encoder that fails here gives None with a warning — the benchmark itself
    still runs and reports its own errors."""

    def __init__(self, recording: Path) -> None:
        self.encoder: Any = None
        self.image: Any = None
        self.before: float | None = None
        self.error: str | None = None
        """Why the reference was not timed (None: it was)."""
        try:
            self.image = next(iter(RecordingReader(recording).frames())).frame.top
            self.encoder = make_monitor_encoder("effnet")
            reference_ms(self.encoder, self.image, 2)  # warm-up: export, session
            self.before = reference_ms(self.encoder, self.image)
        except Exception as exc:  # an auxiliary figure: never the reason a benchmark fails
            self.error = f"machine reference not timed ({recording}): {exc}"
            log.warning("%s", self.error)
            self.encoder = None

    def both(self) -> dict[str, float | None]:
        """``{"before", "after"}`` in ms (None where it could not be timed)."""
        after = None
        if self.encoder is not None:
            try:
                after = reference_ms(self.encoder, self.image)
            except Exception as exc:
                self.error = f"machine reference not timed at the end: {exc}"
                log.warning("%s", self.error)
        r = {"before": self.before, "after": after}
        return {k: (None if v is None else round(v, 2)) for k, v in r.items()}


def _submit_split(eps: list[dict], data_dir: Path, pool) -> dict:
    """Queue one split's episodes on ``pool`` (None: nothing runs until collected): the longest
    recordings first, so the last jobs are short. ``{"by_path", "done"}``."""
    by_path = {str(Path(data_dir) / e["path"]): e for e in eps}

    def size(p: str) -> int:
        try:
            return Path(p).stat().st_size
        except OSError:
            return 0

    order = sorted(by_path, key=size, reverse=True)
    if pool is not None:
        futs = [pool.submit(_score_job, p) for p in order]
        done = (f.result() for f in as_completed(futs))
    else:
        done = (_score_job(p) for p in order)
    return {"by_path": by_path, "done": done}


def _collect_split(split, queued, guards, progress):
    """Every method over every episode of one split (queued by :func:`_submit_split`): (truth,
    y, scores) by episode and arm. Each scoring process returns the operating point it scored
    with; it must be the frozen one (``ThresholdsChanged`` otherwise)."""
    by_path = queued["by_path"]
    truth: dict = {}
    ys: dict = {k: {} for k in guards}
    scores: dict = {k: {} for k in guards}
    if progress:
        progress(f"score {split}", 0, len(by_path))

    def collect(path, out, tr, ops):
        eid = by_path[path]["episode_id"]
        truth[eid] = tr
        for key, per_arm in out.items():
            guards[key].check(ops[key])
            for arm, (y, s) in per_arm.items():
                ys[key][(eid, arm)] = np.asarray(y, bool)
                scores[key][(eid, arm)] = np.asarray(s, float)

    for k, res in enumerate(queued["done"], start=1):
        collect(*res)
        if progress:
            progress(f"score {split}", k, len(by_path))
    return truth, ys, scores


def _json(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def _table_name(split: str) -> str:
    return "table1" if split == "eval" else f"table1_{split}"


def _tables(split, truth, meta, ys, scores, cfg: OfflineConfig, out_dir: Path) -> dict:
    # with label truth an arm's class is its labels' (the ticks'), not the manifest's scenario
    cands = candidate_windows(truth, meta if cfg.truth == "sim" else None)
    wdir = out_dir / "windows"
    wdir.mkdir(parents=True, exist_ok=True)
    per_seed: dict[str, list] = {k: [] for k in ys}
    per_variant: dict[str, list] = {k: [] for k in ys}
    reports = {}
    files = {k: (wdir / f"{split}_{k}.csv").open("w", newline="") for k in ys}
    try:
        writers = {k: csv.writer(fh) for k, fh in files.items()}
        for w in writers.values():
            w.writerow(
                [
                    "seed",
                    "episode_id",
                    "arm",
                    "task",
                    "class",
                    "start_tick",
                    "n_ticks",
                    "trigger",
                    "max_score",
                ]
            )
        for seed in cfg.seeds:
            wins, report = sample_balanced(cands, cfg.n_per_subset, seed)
            reports[seed] = report
            cls = [x.cls for x in wins]
            vkeys = [(x.cls, x.task, meta[x.episode_id].get("variant", "none")) for x in wins]
            for k in ys:
                pred = decisions(wins, ys[k])
                per_seed[k].append(class_rates(pred, cls))
                per_variant[k].append(variant_rates(pred, vkeys))
                for x, p in zip(wins, pred, strict=True):
                    sc = scores[k][(x.episode_id, x.arm)][x.start_tick : x.stop_tick]
                    mx = float(np.nanmax(sc)) if np.isfinite(sc).any() else math.nan
                    writers[k].writerow(
                        [
                            seed,
                            x.episode_id,
                            x.arm,
                            x.task,
                            x.cls,
                            x.start_tick,
                            x.n_ticks,
                            int(p),
                            f"{mx:.5g}",
                        ]
                    )
    finally:
        for fh in files.values():
            fh.close()
    summaries = {k: summarize(v) for k, v in per_seed.items()}

    def rows(keys):
        return [(METHODS[k][0], METHODS[k][1], summaries[k]) for k in keys if k in summaries]

    main = rows(MAIN_BLOCK)
    abl = rows(ABLATION_BLOCK)
    table = format_table(main)
    if len(abl) > 1:
        table += "\n**Component ablations**\n\n" + format_table(abl)
    other = rows([k for k in summaries if k not in (*MAIN_BLOCK, *ABLATION_BLOCK)])
    if other:  # rows of neither block (tools/dev_rows.py's candidates), beside PATCH (full)
        table += "\n**Other rows**\n\n" + format_table([*rows(("patch",)), *other])
    if cfg.truth == "labels":
        n_cands = sum(len(v) for v in cands.values())
        table += (
            f"\nWindows from labels: {n_cands} candidate windows from the labels.json of "
            f"{len(truth)} labelled episodes, {cfg.n_per_subset} drawn per subset and seed.\n"
        )
    name = _table_name(split)
    (out_dir / f"{name}.md").write_text(table)
    order = (*MAIN_BLOCK, *ABLATION_BLOCK, *per_variant)  # rows outside both blocks last
    titles = {k: METHODS[k][0] for k in dict.fromkeys(order) if k in per_variant}
    variants = format_variant_table(per_variant, titles)
    (out_dir / f"{name}_variants.md").write_text(variants)
    write_csv(rows([k for k in METHODS if k in summaries]), out_dir / f"{name}.csv")
    first = reports[cfg.seeds[0]]
    return {
        "table": table,
        "truth": cfg.truth,
        "n_episodes": len(truth),
        "candidates": {f"{t}/{c}": len(v) for (t, c), v in cands.items()},
        "flagged": {
            f"{t}/{c}": r for (t, c), r in first.items() if r["with_replacement"] or r["empty"]
        },
        "summary": {METHODS[k][0]: v for k, v in summaries.items()},
    }


TRUTHS = ("sim", "labels")
"""Where the scored splits' per-tick truth comes from (:attr:`OfflineConfig.truth`)."""


def dataset_labels(data_dir: Path, manifest: dict) -> dict[str, list[dict]]:
    """The labels of a dataset folder's ``labels.json`` (the dashboard export's ``{"windows":
    [{episode_id, arm, t0, t1, cls, ...}]}``), by episode id of the manifest."""
    path = Path(data_dir) / "labels.json"
    try:
        windows = json.loads(path.read_text())["windows"]
    except FileNotFoundError:
        raise DatasetError(
            f"{data_dir} has no labels.json; --truth labels scores a dataset exported from "
            "the dashboard's labels (or give --truth sim)"
        ) from None
    except (ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"{path} is not a labels file ({exc})") from exc
    known = {e["episode_id"] for e in manifest.get("episodes", [])}
    out: dict[str, list[dict]] = {}
    for w in windows:
        try:
            eid = w["episode_id"]
            lab = {"arm": w["arm"], "t0": float(w["t0"]), "t1": float(w["t1"]), "cls": w["cls"]}
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(
                f"{path}: a label without episode_id, arm, t0, t1, cls ({exc})"
            ) from exc
        if eid not in known:
            raise DatasetError(f"{path}: a label of episode {eid!r}, which the manifest lacks")
        if lab["arm"] not in ARMS:
            raise DatasetError(f"{path}: a label of arm {lab['arm']!r}; arms are {ARMS}")
        out.setdefault(eid, []).append(lab)
    return out


def label_truth(
    eps: list[dict], data_dir: Path, labels: dict[str, list[dict]], stride: int
) -> dict[str, dict[str, list]]:
    """Per-tick truth of a split's labelled episodes from their labels
    (:func:`backend.data.labelled.labels_to_ticks` at the recordings' monitor ticks); an arm
    or episode without labels is left out."""
    out: dict[str, dict[str, list]] = {}
    for e in eps:
        mine = labels.get(e["episode_id"])
        if not mine:
            continue
        reader = RecordingReader(Path(data_dir) / e["path"])
        times = [rf.frame.t for rf in reader.frames(every=stride, images=False)]
        arms = {}
        for arm in ARMS:
            try:
                cls, ticks = labels_to_ticks([x for x in mine if x["arm"] == arm], times)
            except LabelError as exc:
                raise DatasetError(f"episode {e['episode_id']}: {exc}") from exc
            if cls is not None:
                arms[arm] = ticks
        if arms:
            out[e["episode_id"]] = arms
    return out


def _split_meta(eps: list[dict]) -> dict[str, dict]:
    """What the tables group one split's episodes by, by episode id."""
    return {
        e["episode_id"]: {
            "scenario": e["config"].get("scenario"),
            "target_arm": e["config"].get("target_arm"),
            "contact_peak_n": (e.get("scenario") or {}).get("contact_peak_n"),
            "variant": (e.get("scenario") or {}).get("variant") or "none",
        }
        for e in eps
    }


def _trace_pick(store: FeatureStore, eps: list[dict], data_dir: Path) -> tuple | None:
    """:func:`pick_trace_episode` over the eval episodes' cached ground truth (no scoring
    needed): ``(episode_id, arm, recording)`` or None."""
    meta = _split_meta(eps)
    c4 = [e for e in eps if meta[e["episode_id"]]["scenario"] == "C4"]
    truth = {}
    for e in c4:
        ep = store.load(Path(data_dir) / e["path"])
        truth[e["episode_id"]] = {arm: ep.truth(arm) for arm in ARMS}
    pick = pick_trace_episode(truth, {e["episode_id"]: meta[e["episode_id"]] for e in c4})
    if pick is None:
        return None
    path = next(Path(data_dir) / e["path"] for e in c4 if e["episode_id"] == pick[0])
    return (*pick, path)


def pick_trace_episode(truth: dict, meta: dict) -> tuple[str, str] | None:
    """The C4 rollout (and its target arm) whose disturbance spends longest present but outside
    the corridor before it first enters it: a C2 → C4 evidence trace."""
    best, best_n = None, -1
    for eid, m in sorted(meta.items()):
        if m["scenario"] != "C4":
            continue
        arm = m["target_arm"]
        ticks = truth[eid][arm]
        hits = [k for k, t in enumerate(ticks) if t.hit]
        if not hits:
            continue
        n_out = sum(1 for t in ticks[: hits[0]] if t.event_present and not t.in_corridor)
        if n_out > best_n:
            best, best_n = (eid, arm), n_out
    return best


def draw_trace(recording: Path, ckpt: Path, arm: str, out_dir: Path) -> Path:
    """Replay the full PATCH monitor over one recording (frames, X, corridor, trigger)."""
    mon = PatchMonitor.from_checkpoint(ckpt)
    stride = mon.config.stride
    res = replay(
        recording,
        mon,
        out_dir / "evidence_trace_C2_C4.csv",
        snapshot_every=12 * stride,
        snapshot_arm=arm,
        stride=stride,
    )
    return evidence_trace(
        res,
        out_dir / "evidence_trace_C2_C4.png",
        arm=arm,
        n_cols=8,
        title=f"{recording.name} — PATCH evidence trace ({arm} arm): outside → inside the corridor",
    )


__all__ = [
    "ABLATION_BLOCK",
    "MAIN_BLOCK",
    "METHODS",
    "TRUTHS",
    "OfflineConfig",
    "PATCH_ROWS",
    "PatchRecipe",
    "dataset_labels",
    "fit_patch_models",
    "label_truth",
    "persistence_calibration",
    "pick_trace_episode",
    "run_offline",
]
