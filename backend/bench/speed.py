"""``patchmon bench speed``: where a monitor's per-tick time goes on this CPU (a benchmark).

Frames come from the caller (a recording, or a short simulated episode the CLI records), so
this module needs no simulator. Any :class:`~monitor.base.Monitor` can be timed; PATCH also
reports its stages (encode / dynamics / corridor + S / evidence + latch).

:func:`speed_results` times, in one run and interleaved (round after round, each monitor's
share of ticks in turn, the order rotated), so that a load that comes and goes on a shared
machine hits every row alike:

- ``patch``: the default PATCH monitor (the shipped checkpoint, or ``ckpt``) at its own frame
  stride, its encoder on the configured runtime (ONNX Runtime unless
  ``PATCHMON_ENCODER_RUNTIME=torch``);
- ``patch-stride1``: the same monitor fed every camera frame (the camera's 30 Hz);
- ``patch-stride1-1lane``: the same on one lane (encoder, geometry and both arms' F_θ in turn,
  each on all the threads), what :meth:`~monitor.patch.PatchMonitor.lanes` buys;
- ``patch-torch``: the same monitor on PyTorch, encoder and F_θ (what the runtime buys);
- ``patch-paper`` / ``patch-light``: untrained paper-sized and light F_θ (same cost as trained),
  the wrist views at the ``wrist_size`` setting; ``patch-light-w256`` (or ``-w128``): the light
  one with its wrist views at the other size (what 128² wrists buy);
- ``fiper``: FIPER-style (a fitted checkpoint, or one fitted on the bench frames themselves);
  ``patch_over_fiper`` is the ratio of the ``patch`` and ``fiper`` times.

Before every round the machine reference (:func:`reference_ms`: the top view encoded alone on
one thread) is timed too: the code is fixed, so it says how fast the machine is right now, and
figures from different hours are compared through it.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from monitor import DEFAULT_CHECKPOINT
from monitor.base import Monitor, load_monitor
from monitor.baselines import FIPERStyle, RNDConfig
from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.encoders import EfficientNetLite0Encoder, make_encoder, make_monitor_encoder
from monitor.features import EpisodeFeatures, FeatureExtractor, TickFeatures, stack_common
from monitor.patch import Calibration, PatchConfig, PatchMonitor
from monitor.training import CacheEntry
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS, Frame
from patchmon.errors import ConfigError
from patchmon.recording import RecordingError, RecordingReader
from patchmon.settings import get_settings

STAGES = ("encode", "dynamics", "geometry", "evidence")
BESIDE = "geometry_beside"
"""PATCH's corridor + S time on its second lane, inside ``encode`` (not added to the total)."""
WARMUP = 5
"""Ticks each monitor runs before it is timed (first-call allocations, the ORT export)."""


def machine() -> str:
    """A one-line description of this machine (for benchmark reports)."""
    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (what shares the cores while timing)."""
    return [round(x, 2) for x in os.getloadavg()]


def frames_from_recording(path: Path, n: int, stride: int = 1) -> list[Frame]:
    """The first ``n`` monitor frames (every ``stride``-th recorded frame) of a recording."""
    out: list[Frame] = []
    for rf in RecordingReader(path).frames(every=stride):
        out.append(rf.frame)
        if len(out) >= n:
            break
    if not out:
        raise RecordingError(f"{path} has no intact frame to time the monitor on")
    return out


def untrained_patch(
    cell: CellConfig, dynamics: DynamicsConfig, wrist_size: int | None = None
) -> PatchMonitor:
    """A PATCH monitor with randomly initialised F_θ (same cost as a trained one), its wrist
    views at ``wrist_size`` (default the setting's)."""
    models = {arm: LatentDynamics(dynamics) for arm in ARMS}
    cal = {arm: Calibration(1.0, 0.5) for arm in ARMS}
    enc = (
        make_monitor_encoder("effnet")
        if wrist_size is None
        else make_encoder("effnet", wrist_size=wrist_size)
    )
    return PatchMonitor(cell, PatchConfig(), enc, models, cal)


# --------------------------------------------------------------------------- FIPER-style


def _episode_features(ticks: Sequence[TickFeatures], encoder: str) -> EpisodeFeatures:
    """The extracted ``ticks`` of one run as an in-memory episode (no ground truth)."""
    n = len(ticks)
    entry = CacheEntry(
        source="bench",
        z_top=np.stack([t.z_top[encoder] for t in ticks]).astype(np.float16),
        z_wrist=np.stack([t.z_wrist[encoder] for t in ticks]).astype(np.float16),
        **stack_common(ticks),
    )
    H = max(t.chunk.shape[1] for t in ticks)
    chunk = np.zeros((n, *ticks[0].chunk.shape[:1], H, ticks[0].chunk.shape[2]), np.float16)
    for k, t in enumerate(ticks):
        chunk[k, :, : t.chunk.shape[1]] = t.chunk
    none = np.zeros((n, len(ARMS)), bool)
    return EpisodeFeatures(
        source="bench",
        latents={encoder: entry},
        S=np.stack([t.S for t in ticks]),
        P=np.stack([t.P for t in ticks]),
        effort=np.stack([t.effort for t in ticks]),
        chunk=chunk,
        ends=np.stack([t.ends for t in ticks]),
        gt_class=np.full((n, len(ARMS)), "", dtype="<U4"),
        gt_present=none,
        gt_in_corridor=none.copy(),
    )


def fiper_on_frames(frames: Sequence[Frame], cell: CellConfig) -> FIPERStyle:
    """A FIPER-style monitor fitted and calibrated on ``frames``' own features. Its per-tick
    cost (encode, the shared features, the RND MLP pair, ACE) does not depend on what it
    learned, so the bench needs no dataset; pass a fitted checkpoint to time that instead."""
    mon = FIPERStyle(cfg=RNDConfig(epochs=2))
    enc = mon.encoders[0]
    ticks = FeatureExtractor(cell, {enc: make_monitor_encoder(enc)}).extract_many(frames)
    while len(ticks) <= mon.window:  # its windowed sums want an episode longer than the window
        ticks = ticks + ticks
    ep = _episode_features(ticks, enc)
    # D_clean: copies of the same run, enough for its clean-rollout rule to give finite
    # thresholds (what they are does not change what a tick costs)
    mon.fit_features([ep], [ep] * 20, cell)
    return mon


# --------------------------------------------------------------------------- the run


@dataclass
class _Row:
    name: str
    title: str
    monitor: Monitor
    frames: Sequence[Frame]
    stride: int
    runtime: str
    round_ms: list[float] = field(default_factory=list)
    seconds: float = 0.0
    ticks: int = 0
    stages: dict[str, float] = field(default_factory=dict)

    def result(self) -> dict[str, Any]:
        ms = 1e3 * self.seconds / self.ticks
        stages = {k: round(1e3 * v / self.ticks, 2) for k, v in self.stages.items()}
        return {
            "name": self.name,
            "title": self.title,
            "ms_per_tick": round(ms, 2),
            "hz": round(1e3 / ms, 2),
            "stride": self.stride,
            "camera_hz": round(self.stride * 1e3 / ms, 2),
            "encoder_runtime": self.runtime,
            "lanes": self.monitor.lanes() if isinstance(self.monitor, PatchMonitor) else 1,
            "stages": stages,
            "round_ms": [round(x, 2) for x in self.round_ms],
        }


def _runtime_of(mon: Monitor) -> str:
    """The encoder runtime a monitor runs on (PATCH's own encoder, or its feature pass's)."""
    enc = mon.encoder if isinstance(mon, PatchMonitor) else None
    if enc is None:
        enc = next(iter(mon.extractor().encoders.values()))
    return str(getattr(enc, "runtime", "torch"))


REFERENCE_CALLS = 5
"""Calls of the machine reference per round (:func:`reference_ms`)."""


def reference_ms(encoder: Any, image: np.ndarray, calls: int = REFERENCE_CALLS) -> float:
    """The machine reference: the median ms of ``calls`` encodings of one top view alone, one
    thread (the monitor's longest single call). The code is fixed, so this moves only with
    the machine, and a tick's time follows it (docs/BENCHMARKS.md reads every timing beside
    it)."""
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        encoder.encode([image], threads=1)
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


def _time_rounds(
    rows: Sequence[_Row], n: int, rounds: int, reference: Callable[[], float] | None = None
) -> list[float]:
    """Time ``n`` ticks of every row in ``rounds`` interleaved slices (order rotated); with
    ``reference``, call it before every round and return its values (ms)."""
    refs: list[float] = []
    for row in rows:  # warm-up: first calls, the ORT export and its sessions
        row.monitor.reset()
        for f in row.frames[:WARMUP]:
            row.monitor.step(f)
    per = -(-n // rounds)
    for r in range(rounds):
        lo, hi = WARMUP + r * per, WARMUP + min(n, (r + 1) * per)
        if lo >= hi:
            break
        if reference is not None:
            refs.append(reference())
        for row in (*rows[r % len(rows) :], *rows[: r % len(rows)]):
            mon = row.monitor
            mon.reset()
            timings = getattr(mon, "timings", None)
            if timings is not None:
                timings.clear()
            t0 = time.perf_counter()
            for f in row.frames[lo:hi]:
                mon.step(f)
            dt = time.perf_counter() - t0
            row.seconds += dt
            row.ticks += hi - lo
            row.round_ms.append(1e3 * dt / (hi - lo))
            for k in (*STAGES, BESIDE) if timings is not None else ():
                if k in timings or k in STAGES:
                    row.stages[k] = row.stages.get(k, 0.0) + timings.get(k, 0.0)
    return refs


def speed_results(
    recorded: Sequence[Frame],
    cell: CellConfig,
    *,
    frames: int = 40,
    ckpt: Path | None = None,
    fiper: Path | None = None,
    threads: int = 2,
    rounds: int = 3,
) -> dict[str, Any]:
    """Per-tick times of the monitors named in the module docstring on ``recorded`` (consecutive
    camera frames: at least ``(WARMUP + frames) × stride`` of them), as the JSON object of
    ``patchmon bench speed --json``."""
    torch.set_num_threads(threads)
    load_before = load_average()
    path = Path(ckpt) if ckpt is not None else DEFAULT_CHECKPOINT
    default = PatchMonitor.from_checkpoint(path)
    stride = int(default.config.stride)
    need = (WARMUP + frames) * stride
    if len(recorded) < need:
        raise ConfigError(
            f"timing {frames} ticks at stride {stride} needs {need} recorded frames, got "
            f"{len(recorded)}: record a longer episode or ask for fewer --frames"
        )
    at_stride = list(recorded[::stride])
    every = list(recorded)
    one_lane = PatchMonitor.from_checkpoint(path)  # the sequential path, everything in turn
    one_lane.max_lanes = 1
    torch_mon = PatchMonitor.from_checkpoint(path)  # the PyTorch path: encoder and F_θ
    if isinstance(torch_mon.encoder, EfficientNetLite0Encoder):
        torch_mon.encoder.runtime = "torch"
    for model in torch_mon.models.values():
        model.runtime = "torch"
    fiper_mon = load_monitor(fiper) if fiper is not None else fiper_on_frames(at_stride, cell)
    if fiper_mon.name != "fiper":
        raise ConfigError(f"{fiper} holds monitor {fiper_mon.name!r}, not a FIPER-style one")
    if fiper_mon.cell is None:
        fiper_mon.cell = cell
    wrist = get_settings().wrist_size
    other = 128 if wrist == 256 else 256
    specs: list[tuple[str, str, Monitor, list[Frame], int]] = [
        ("patch", f"PATCH {path.name} (stride {stride}, {_wrist_title(default)})", default,
         at_stride, stride),
        ("patch-stride1", f"PATCH {path.name} (stride 1)", PatchMonitor.from_checkpoint(path),
         every, 1),
        ("patch-stride1-1lane", f"PATCH {path.name} (stride 1, one lane)", one_lane, every, 1),
        ("patch-torch", f"PATCH {path.name}, PyTorch", torch_mon, at_stride, stride),
        ("patch-paper", f"{_dyn_title('paper', paper := DynamicsConfig.paper())}, wrists {wrist}²",
         untrained_patch(cell, paper), at_stride, stride),
        ("patch-light", f"{_dyn_title('light', light := DynamicsConfig.light())}, wrists {wrist}²",
         untrained_patch(cell, light), at_stride, stride),
        (f"patch-light-w{other}", f"{_dyn_title('light', light)}, wrists {other}²",
         untrained_patch(cell, light, other), at_stride, stride),
        ("fiper", "FIPER-style", fiper_mon, at_stride, stride),
    ]  # fmt: skip
    rows = [_Row(n, t, m, fr, s, _runtime_of(m)) for n, t, m, fr, s in specs]
    top = every[0].top
    reference_ms(default.encoder, top, 2)  # warm-up: the session of one thread
    refs = _time_rounds(rows, frames, rounds, lambda: reference_ms(default.encoder, top))
    results = [r.result() for r in rows]
    by = {r["name"]: r for r in results}
    return {
        "monitors": results,
        "patch_over_fiper": round(by["patch"]["ms_per_tick"] / by["fiper"]["ms_per_tick"], 3),
        "reference_ms": round(float(np.median(refs)), 2),
        "reference_round_ms": [round(x, 2) for x in refs],
        "threads": torch.get_num_threads(),
        "frames": frames,
        "rounds": rounds,
        "machine": machine(),
        "load_avg_before": load_before,
        "load_avg_after": load_average(),
    }


def _dyn_title(preset: str, cfg: DynamicsConfig) -> str:
    return f"{preset} dynamics ({cfg.hidden} wide, {cfg.n_res} res)"


def _wrist_title(mon: PatchMonitor) -> str:
    return f"wrists {mon.encoder.wrist_size}²"


def component_results(
    recorded: Sequence[Frame], *, threads: int = 2, repeats: int = 20
) -> dict[str, Any]:
    """Per-call milliseconds of the two networks on each runtime, interleaved call by call (the
    ratio is what the runtime buys under whatever load there is): the encoder on a tick's three
    images (preprocessing and projection included) and F_θ, light and paper-sized, on one
    window. Medians over ``repeats``."""
    torch.set_num_threads(threads)
    load_before = load_average()
    f = recorded[0]
    images = [f.top, *(f.wrist[a] for a in ARMS)]
    enc = {rt: EfficientNetLite0Encoder("s16", runtime=rt) for rt in ("onnx", "torch")}
    calls: dict[str, Any] = {
        f"encoder 3 images, {rt}": (lambda e=e: e.encode(images)) for rt, e in enc.items()
    }
    for name, cfg in (("light", DynamicsConfig.light()), ("paper", DynamicsConfig.paper())):
        for rt in ("onnx", "torch"):
            model = LatentDynamics(cfg, runtime=rt).eval()
            hist = torch.randn(1, cfg.L, cfg.channels, cfg.grid, cfg.grid)
            x = (hist, hist.clone(), torch.randn(1, cfg.n_states, cfg.state_dim),
                 torch.randn(1, cfg.n_actions, cfg.action_dim))  # fmt: skip
            calls[f"F_θ {name} one window, {rt}"] = lambda m=model, x=x: m(*x)
    times: dict[str, list[float]] = {k: [] for k in calls}
    with torch.inference_mode():
        for call in calls.values():  # warm-up: the exports, first allocations
            call()
            call()
        for _ in range(repeats):
            for k, call in calls.items():
                t0 = time.perf_counter()
                call()
                times[k].append(1e3 * (time.perf_counter() - t0))
    return {
        "components": {k: round(float(np.median(v)), 2) for k, v in times.items()},
        "threads": torch.get_num_threads(),
        "machine": machine(),
        "load_avg_before": load_before,
        "load_avg_after": load_average(),
    }


def speed_table(res: dict[str, Any]) -> list[str]:
    """The human table of :func:`speed_results` (or :func:`component_results`)."""
    if "components" in res:
        head = (
            f"machine: {res['machine']}, threads {res['threads']}, load average "
            f"{res['load_avg_before']} → {res['load_avg_after']}; median ms per call"
        )
        return [head, *(f"{k:<36}{v:>10.2f}" for k, v in res["components"].items())]
    cols = ("lanes", *STAGES, "beside", "total", "Hz", "cam Hz")
    wide = max(40, *(len(m["title"]) + 2 for m in res["monitors"]))
    lines = [
        f"machine: {res['machine']}, torch / ONNX Runtime threads {res['threads']}, "
        f"load average {res['load_avg_before']} → {res['load_avg_after']}",
        f"machine reference (the top view encoded alone, one thread): {res['reference_ms']:.1f}"
        f" ms, rounds {res['reference_round_ms']}",
        f"{'model':<{wide}}{'runtime':>8}" + "".join(f"{c:>10}" for c in cols),
    ]
    for m in res["monitors"]:
        st = m["stages"]
        cells = [f"{m.get('lanes', 1):>10}"]
        cells += [f"{st[s]:>10.1f}" if s in st else f"{'-':>10}" for s in (*STAGES, BESIDE)]
        cells += [f"{m['ms_per_tick']:>10.1f}", f"{m['hz']:>10.1f}", f"{m['camera_hz']:>10.1f}"]
        lines.append(f"{m['title']:<{wide}}{m['encoder_runtime']:>8}" + "".join(cells))
    lines.append(
        f"PATCH / FIPER-style time ratio {res['patch_over_fiper']:.2f} (paper 4.6). ms per "
        "monitor tick, both arms (top + 2 wrist images); cam Hz = camera frames per second at "
        f"the row's stride; {res['frames']} ticks in {res['rounds']} interleaved rounds; with 2 "
        "lanes corridor + S are drawn beside the encoder ('beside', inside 'encode')"
    )
    return lines


__all__ = [
    "component_results",
    "fiper_on_frames",
    "frames_from_recording",
    "load_average",
    "machine",
    "speed_results",
    "speed_table",
    "untrained_patch",
]
