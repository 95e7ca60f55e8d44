"""Per-tick monitor features, computed once per recording and shared by every monitor.

Everything a monitor of the offline benchmark reads is a function of the recorded frame alone,
not of any monitor's state: the frozen encoders' latents of the top and wrist views, each
arm's projected execution corridor P_t (eq. 5) and self-motion support S_t, the robot state,
the executed action, the active chunk and the endpoints of the policy's sampled chunks (for
FIPER's action-chunk entropy). :class:`FeatureExtractor` computes them for one frame (the
live path: a baseline's ``step(frame)``); :class:`FeatureStore` computes them for whole
recordings at the monitor's stride, in parallel worker processes, and keeps them on disk:

- the latents go into :class:`~monitor.training.LatentCache` entries (one per encoder), so the
  latent-dynamics training of the same run finds them cached;
- ``effnet`` and ``effnet-shallow`` come out of **one** backbone pass
  (:func:`~monitor.encoders.encode_shared`);
- the rest (S, P, chunks, endpoints, effort, ground truth) is one ``<stem>-<key>.bench/``
  folder per recording next to them, keyed by the file (path, size, mtime), the cell's
  geometry and the geometry settings.

A tick whose cameras, joint states or policy are missing or non-finite is stored with
``valid = False`` (latents zero, maps zero); every monitor holds (fails safe) on such a tick.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from monitor.encoders import encode_shared, make_encoder
from monitor.geometry import CellGeometry
from monitor.training import CACHE_FORMAT, LatentCache
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS, JOINT_DIM, ArmTruth, Frame
from patchmon.errors import PatchmonError
from patchmon.recording import RecordingReader
from patchmon.settings import DEFAULTS, get_settings

log = logging.getLogger(__name__)

FEATURE_FORMAT = 2
"""2: ``ends`` holds 257 endpoints per tick and arm (1: 33)."""
N_ENDS = 257
"""Chunk endpoints kept per tick and arm (NaN where fewer): the active chunk's, then the
policy's ``sample_ends`` where it gives them (the learned policy: 256 MC-dropout draws,
FIPER's count), else its ``samples``' last rows (the scripted policy: 4), up to 256."""
BENCH_ENCODERS: tuple[str, ...] = ("effnet", "effnet-shallow")


class FeatureError(PatchmonError, RuntimeError):
    pass


def _stack_f16(arrays: Sequence[np.ndarray]) -> np.ndarray:
    """``np.stack(arrays).astype(np.float16)`` without the float32 stack in between (each array
    is rounded straight into its row: the same values, a third of the memory traffic)."""
    out = np.empty((len(arrays), *np.shape(arrays[0])), np.float16)
    for k, a in enumerate(arrays):
        out[k] = a
    return out


def _trim_ends(ends: np.ndarray) -> np.ndarray:
    """``ends`` (T, 2, N_ENDS, 3) cut to the most endpoints any tick holds (rows fill from 0,
    so nothing is lost): a scripted episode keeps 5 of the 257 slots."""
    used = int(np.isfinite(ends).all(axis=-1).sum(axis=-1).max(initial=0))
    return ends[:, :, : max(used, 1)]


@dataclass(frozen=True)
class TickTruth:
    """Ground truth of one arm at one monitor tick (a slice of :class:`ArmTruth`), for
    scoring only: monitors never see it."""

    event_class: str | None
    event_present: bool
    in_corridor: bool

    @classmethod
    def of(cls, at: ArmTruth) -> TickTruth:
        return cls(at.event_class, bool(at.event_present), bool(at.in_corridor))

    @property
    def hit(self) -> bool:
        """The disturbance is present and inside this arm's corridor."""
        return self.event_present and self.in_corridor


@dataclass(frozen=True)
class GeometrySettings:
    """The corridor / self-motion settings the maps are computed with (PatchConfig's)."""

    corridor_stride: int = DEFAULTS.corridor_stride
    blend_steps: int = DEFAULTS.blend_steps
    self_motion_horizon: int = DEFAULTS.self_motion_horizon

    @classmethod
    def of(cls, config: Any) -> GeometrySettings:
        return cls(config.corridor_stride, config.blend_steps, config.self_motion_horizon)


@dataclass
class TickFeatures:
    """The features of one monitor tick. ``z_top[enc]`` (C, h, w), ``z_wrist[enc]`` (2, C, h, w);
    ``S``, ``P`` (2, h, w) per arm in ARMS order; ``q``, ``tau``, ``action`` (2, 7); ``effort``
    (2,); ``chunk`` (2, H, 7); ``ends`` (2, N_ENDS, 3) TCP endpoints (NaN where absent);
    ``policy_emb`` (2, D) the policies' own observation embeddings, or None unless both arms'
    policies give one (:attr:`patchmon.contracts.PolicyContext.embedding`)."""

    seq: int
    t: float
    valid: bool
    reason: str | None
    z_top: dict[str, np.ndarray]
    z_wrist: dict[str, np.ndarray]
    S: np.ndarray
    P: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    effort: np.ndarray
    action: np.ndarray
    chunk_step: np.ndarray
    chunk: np.ndarray
    ends: np.ndarray
    policy_id: list[str] = field(default_factory=lambda: ["", ""])
    policy_emb: np.ndarray | None = None
    paused: np.ndarray | None = None
    """(2,) bool: the arms' policies are held (a live frame's; a stored tick has none)."""


def _policy_embedding(f: Frame) -> np.ndarray | None:
    """Both arms' policy embeddings ``(2, D)`` — NaN for an arm whose actor gives none this
    tick (a recovery skill drives it) — or None where no arm gives one (or sizes differ)."""
    embs = [getattr(f.policy.get(a), "embedding", None) for a in ARMS]
    have = [e for e in embs if e is not None]
    if not have or len({e.shape for e in have}) != 1:
        return None
    nan = np.full(have[0].shape, np.nan, np.float32)
    return np.stack([nan if e is None else e for e in embs]).astype(np.float32)


class FeatureExtractor:
    """Frame → :class:`TickFeatures` for one cell and a set of encoders (by registry name): the
    one frame path. PATCH's live step encodes its views (:meth:`latents`) and draws its maps
    (:meth:`arm_maps`) here too, so a frame gives it the features the benchmark stores."""

    def __init__(
        self,
        cell: CellConfig,
        encoders: dict[str, Any],
        geometry: GeometrySettings | None = None,
        *,
        cell_geometry: CellGeometry | None = None,
    ) -> None:
        """``cell_geometry``: the cell's :class:`CellGeometry` where the caller holds one."""
        self.cell = cell
        self.encoders = dict(encoders)
        self.geometry = geometry or GeometrySettings()
        self.geo = cell_geometry or CellGeometry(cell)
        self.top, self.grid = self.geo.top, self.geo.grid
        self.roi, self.kins = self.geo.roi, self.geo.kins

    @property
    def C(self) -> int:
        """Latent channels (every encoder's)."""
        return next(iter(self.encoders.values())).channels

    @property
    def g(self) -> int:
        """Latent grid side."""
        return next(iter(self.encoders.values())).grid

    def arm_problem(self, frame: Frame, arm: str) -> str | None:
        """Why ``arm`` cannot be monitored on this frame (the first reason), or None."""
        st, pol = frame.arms.get(arm), frame.policy.get(arm)
        if st is None:
            return f"no joint state for arm '{arm}'"
        if not st.finite():
            return f"arm '{arm}' reports non-finite joint states (NaN/inf in q or tau)"
        if pol is None:
            return f"no policy context for arm '{arm}'"
        if not np.all(np.isfinite(pol.chunk)):
            return f"arm '{arm}' action chunk contains NaN/inf"
        if frame.wrist.get(arm) is None:
            return f"camera 'wrist_{arm}' returned no frame"
        return None

    def problem(self, frame: Frame) -> str | None:
        """Why this frame cannot be scored (the first reason), or None."""
        if frame.top is None:
            return "camera 'top' returned no frame"
        for arm in ARMS:
            reason = self.arm_problem(frame, arm)
            if reason is not None:
                return reason
        return None

    def latents(
        self,
        tops: Sequence[np.ndarray],
        wrists: Sequence[np.ndarray],
        *,
        threads: int | None = None,
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Every encoder's latents of top views and wrist views: ``({name: (len(tops), C, g,
        g)}, {name: (len(wrists), C, g, g)})``. One encoder that sees both at one size encodes
        them in one call; otherwise each kind in one pass (the EfficientNet cuts share it,
        :func:`~monitor.encoders.encode_shared`). ``threads``: ONNX Runtime threads of one
        encoder's calls (None: torch's count)."""
        names = list(self.encoders)
        if len(names) > 1:
            encs = [self.encoders[n] for n in names]
            zt = encode_shared(encs, tops) if len(tops) else [self._none(n) for n in names]
            zw = (
                encode_shared(encs, wrists, wrist=True)
                if len(wrists)
                else [self._none(n) for n in names]
            )
            return dict(zip(names, zt, strict=True)), dict(zip(names, zw, strict=True))
        name = names[0]
        enc = self.encoders[name]
        kw = {} if threads is None else {"threads": threads}
        if enc.wrist_size >= enc.input_size:  # every view at one size: one call
            views = [*tops, *wrists]
            z = enc.encode(views, **kw) if views else self._none(name)
            return {name: z[: len(tops)]}, {name: z[len(tops) :]}
        zt = enc.encode(tops, **kw) if len(tops) else self._none(name)
        zw = enc.encode_wrist(wrists, **kw) if len(wrists) else self._none(name)
        return {name: zt}, {name: zw}

    def _none(self, name: str) -> np.ndarray:
        enc = self.encoders[name]
        return np.empty((0, enc.channels, enc.grid, enc.grid), np.float32)

    def arm_maps(
        self, frame: Frame, arm: str, *, corridor: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``arm``'s self-motion support S_t (eq. 4; a held arm follows no chunk, so then its
        body only) and its corridor P_t (eq. 5; None with ``corridor=False``), ``(h, w)``
        float32 each."""
        gs = self.geometry
        st, pol = frame.arms[arm], frame.policy[arm]
        S = self.geo.self_motion(
            arm,
            st,
            pol,
            horizon_steps=0 if pol.paused else gs.self_motion_horizon,
            blend_steps=gs.blend_steps,
        )
        P = (
            self.geo.corridor(arm, st, pol, stride=gs.corridor_stride, blend_steps=gs.blend_steps)
            if corridor
            else None
        )
        return S, P

    def extract(self, frame: Frame) -> TickFeatures:
        return self.extract_many([frame])[0]

    def extract_many(self, frames: Sequence[Frame]) -> list[TickFeatures]:
        reasons = [self.problem(f) for f in frames]
        ok = [f for f, r in zip(frames, reasons, strict=True) if r is None]
        names = list(self.encoders)
        z_top: dict[str, np.ndarray] = {}
        z_wrist: dict[str, np.ndarray] = {}
        if ok:
            z_top, wrist = self.latents([f.top for f in ok], [f.wrist[a] for f in ok for a in ARMS])
            z_wrist = {
                n: zw.reshape(len(ok), len(ARMS), self.C, self.g, self.g) for n, zw in wrist.items()
            }
        out, k = [], 0
        for f, reason in zip(frames, reasons, strict=True):
            if reason is None:
                out.append(
                    self._tick(
                        f, {n: z_top[n][k] for n in names}, {n: z_wrist[n][k] for n in names}
                    )
                )
                k += 1
            else:
                out.append(self._invalid(f, reason))
        return out

    def _tick(self, f: Frame, zt: dict, zw: dict) -> TickFeatures:
        n = len(ARMS)
        S = np.zeros((n, *self.grid.shape), np.float32)
        P = np.zeros_like(S)
        ends = np.full((n, N_ENDS, 3), np.nan, np.float32)
        H = max(len(f.policy[a].chunk) for a in ARMS)
        chunk = np.zeros((n, H, JOINT_DIM), np.float32)
        for i, arm in enumerate(ARMS):
            pol = f.policy[arm]
            kin = self.kins[arm]
            S[i], P[i] = self.arm_maps(f, arm)
            rows = [pol.chunk[-1]]
            ends_of = getattr(pol, "sample_ends", None)
            if ends_of is not None:
                rows += list(ends_of[: N_ENDS - 1])
            elif pol.samples is not None:
                rows += [s[-1] for s in pol.samples[: N_ENDS - 1]]
            rows_arr = np.asarray(rows, np.float64)
            if np.all(np.isfinite(rows_arr)):
                ends[i, : len(rows)] = kin.tcp_path(rows_arr)
            chunk[i, : len(pol.chunk)] = pol.chunk
        return TickFeatures(
            seq=f.seq,
            t=f.t,
            valid=True,
            reason=None,
            z_top=zt,
            z_wrist=zw,
            S=S,
            P=P,
            q=np.stack([f.arms[a].q for a in ARMS]).astype(np.float32),
            tau=np.stack([f.arms[a].tau for a in ARMS]).astype(np.float32),
            effort=np.array([f.arms[a].gripper_effort for a in ARMS], np.float32),
            action=np.stack([f.policy[a].chunk[f.policy[a].chunk_step] for a in ARMS]).astype(
                np.float32
            ),
            chunk_step=np.array([f.policy[a].chunk_step for a in ARMS], np.int32),
            chunk=chunk,
            ends=ends,
            policy_id=[f.policy[a].policy_id for a in ARMS],
            policy_emb=_policy_embedding(f),
            paused=np.array([bool(f.policy[a].paused) for a in ARMS]),
        )

    def _invalid(self, f: Frame, reason: str) -> TickFeatures:
        n = len(ARMS)
        nanv = np.full((n, JOINT_DIM), np.nan, np.float32)
        q, tau, act = nanv.copy(), nanv.copy(), nanv.copy()
        step = np.full(n, -1, np.int32)
        pid = ["", ""]
        for i, arm in enumerate(ARMS):
            st, pol = f.arms.get(arm), f.policy.get(arm)
            if st is not None:
                q[i], tau[i] = st.q, st.tau
            if pol is not None:
                act[i], step[i], pid[i] = pol.chunk[pol.chunk_step], pol.chunk_step, pol.policy_id
        zeros = np.zeros((self.C, self.g, self.g), np.float32)
        return TickFeatures(
            seq=f.seq,
            t=f.t,
            valid=False,
            reason=reason,
            z_top={k: zeros for k in self.encoders},
            z_wrist={k: np.zeros((n, self.C, self.g, self.g), np.float32) for k in self.encoders},
            S=np.zeros((n, *self.grid.shape), np.float32),
            P=np.zeros((n, *self.grid.shape), np.float32),
            q=q,
            tau=tau,
            effort=np.full(n, np.nan, np.float32),
            action=act,
            chunk_step=step,
            chunk=np.zeros((n, 1, JOINT_DIM), np.float32),
            ends=np.full((n, N_ENDS, 3), np.nan, np.float32),
            policy_id=pid,
        )


# --------------------------------------------------------------------------- episodes

_EXTRA = ("S", "P", "effort", "chunk", "ends", "gt_class", "gt_present", "gt_in_corridor")
_OPTIONAL = ("policy_emb",)
"""Extras only an episode of a policy that gives them has (zeros on ticks without one)."""


@dataclass
class EpisodeFeatures:
    """The features of one recording at one stride: T ticks.

    ``latents[enc]`` is the encoder's :class:`~monitor.training.CacheEntry` (z_top, z_wrist,
    q, tau, action, chunk_step, policy_id, seq, t, valid); ``S``, ``P`` (T, 2, h, w) float16;
    ``effort`` (T, 2); ``chunk`` (T, 2, H, 7) float16; ``ends`` (T, 2, N_ENDS, 3);
    ``gt_class`` (T, 2) str ("" = none), ``gt_present``, ``gt_in_corridor`` (T, 2) bool.
    """

    source: str
    latents: dict[str, Any]
    S: npt.NDArray
    P: npt.NDArray
    effort: npt.NDArray
    chunk: npt.NDArray
    ends: npt.NDArray
    gt_class: npt.NDArray
    gt_present: npt.NDArray
    gt_in_corridor: npt.NDArray
    meta: dict[str, Any] = field(default_factory=dict)
    policy_emb: npt.NDArray | None = None
    """(T, 2, D) the policies' own observation embeddings (zeros on invalid ticks), or None
    for an episode whose policies give none (the scripted experts)."""

    @property
    def base(self):
        return next(iter(self.latents.values()))

    @property
    def n_ticks(self) -> int:
        return int(self.base.n_frames)

    @property
    def valid(self) -> np.ndarray:
        return np.asarray(self.base.valid, bool)

    def tick(self, k: int, encoders: Sequence[str] | None = None) -> TickFeatures:
        b = self.base
        names = list(encoders) if encoders is not None else list(self.latents)
        return TickFeatures(
            seq=int(b.seq[k]),
            t=float(b.t[k]),
            valid=bool(b.valid[k]),
            reason=None if b.valid[k] else "recorded tick incomplete (camera, state or chunk)",
            z_top={n: np.asarray(self.latents[n].z_top[k], np.float32) for n in names},
            z_wrist={n: np.asarray(self.latents[n].z_wrist[k], np.float32) for n in names},
            S=np.asarray(self.S[k], np.float32),
            P=np.asarray(self.P[k], np.float32),
            q=np.asarray(b.q[k]),
            tau=np.asarray(b.tau[k]),
            effort=np.asarray(self.effort[k]),
            action=np.asarray(b.action[k]),
            chunk_step=np.asarray(b.chunk_step[k]),
            chunk=np.asarray(self.chunk[k], np.float32),
            ends=np.asarray(self.ends[k]),
            policy_id=[str(x) for x in b.policy_id[k]],
            policy_emb=None if self.policy_emb is None else np.asarray(self.policy_emb[k]),
        )

    def truth(self, arm: str) -> list:

        i = ARMS.index(arm)
        return [
            TickTruth(str(c) or None, bool(p), bool(ic))
            for c, p, ic in zip(
                self.gt_class[:, i], self.gt_present[:, i], self.gt_in_corridor[:, i], strict=True
            )
        ]


def stack_common(ticks: Sequence[TickFeatures]) -> dict[str, np.ndarray]:
    """The per-tick arrays every encoder's cache entry shares: q, tau, action, chunk_step,
    policy_id, seq, t, valid (stacked over ``ticks``)."""
    n = len(ticks)
    return {
        "q": np.stack([t.q for t in ticks]),
        "tau": np.stack([t.tau for t in ticks]),
        "action": np.stack([t.action for t in ticks]),
        "chunk_step": np.stack([t.chunk_step for t in ticks]),
        "policy_id": np.array([t.policy_id for t in ticks], dtype=np.str_).reshape(n, 2),
        "seq": np.array([t.seq for t in ticks], np.int64),
        "t": np.array([t.t for t in ticks], np.float64),
        "valid": np.array([t.valid for t in ticks], bool),
    }


class FeatureStore:
    """Features of recordings, computed once (in parallel) and cached under ``cache_dir``."""

    def __init__(
        self,
        cache_dir: Path | str,
        cell: CellConfig,
        encoders: Sequence[str] = BENCH_ENCODERS,
        *,
        stride: int = DEFAULTS.monitor_stride,
        geometry: GeometrySettings | None = None,
        wrist_size: int | None = None,
    ) -> None:
        """``wrist_size``: the side the wrist views are encoded at (default the ``wrist_size``
        setting); its latents are cached apart from those of another size."""
        self.dir = Path(cache_dir)
        self.cell = cell
        self.stride = int(stride)
        self.geometry = geometry or GeometrySettings()
        self.encoder_names = tuple(encoders)
        self.wrist_size = int(wrist_size) if wrist_size else get_settings().wrist_size
        self.encoders = {n: make_encoder(n, wrist_size=self.wrist_size) for n in self.encoder_names}
        self.caches = {
            n: LatentCache(self.dir, e, stride=self.stride, progress=False)
            for n, e in self.encoders.items()
        }
        self._extractor: FeatureExtractor | None = None
        self.computed = 0

    @property
    def extractor(self) -> FeatureExtractor:
        if self._extractor is None:
            self._extractor = FeatureExtractor(self.cell, self.encoders, self.geometry)
        return self._extractor

    def _extra_dir(self, path: Path) -> Path:
        p = Path(path).resolve()
        st = p.stat()
        geo = json.dumps(
            {
                "cell": self.cell.to_dict(),
                "geometry": self.geometry.__dict__,
                "stride": self.stride,
                "format": FEATURE_FORMAT,
            },
            sort_keys=True,
            default=str,
        )
        key = hashlib.sha256(f"{p}|{st.st_size}|{st.st_mtime_ns}|{geo}".encode()).hexdigest()
        return self.dir / f"{p.stem}-{key[:20]}.bench"

    def cached(self, path: Path) -> bool:
        return (self._extra_dir(path) / "meta.json").is_file() and all(
            (c.entry_dir(path) / "meta.json").is_file() for c in self.caches.values()
        )

    def get(self, path: Path | str) -> EpisodeFeatures:
        path = Path(path)
        if not self.cached(path):
            self.compute(path)
        return self.load(path)

    def load(self, path: Path | str) -> EpisodeFeatures:
        path = Path(path)
        latents = {n: c.get(path) for n, c in self.caches.items()}  # cached: no encoding
        d = self._extra_dir(path)
        meta = json.loads((d / "meta.json").read_text())
        arrays = {
            k: np.load(d / f"{k}.npy", mmap_mode="r" if k in ("S", "P", "chunk") else None)
            for k in _EXTRA
        }
        for k in _OPTIONAL:
            if (d / f"{k}.npy").exists():
                arrays[k] = np.load(d / f"{k}.npy")
        ep = EpisodeFeatures(source=str(path), latents=latents, meta=meta, **arrays)
        if any(len(e.seq) != ep.n_ticks for e in latents.values()) or len(ep.S) != ep.n_ticks:
            raise FeatureError(f"cached features of {path} disagree in length; delete {self.dir}")
        return ep

    def compute(self, path: Path, progress: Callable[[int, int], None] | None = None) -> None:
        """Read the recording once, extract every stride-th frame, write the cache entries."""

        reader = RecordingReader(path)
        ticks, truths = [], []
        batch: list[Frame] = []
        batch_truth: list = []

        def flush() -> None:
            ticks.extend(self.extractor.extract_many(batch))
            truths.extend(batch_truth)
            batch.clear()
            batch_truth.clear()

        total = -(-reader.n_frames // self.stride)
        for rf in reader.frames(every=self.stride):
            batch.append(rf.frame)
            batch_truth.append(rf.truth)
            if len(batch) >= 2:
                flush()
                if progress:
                    progress(len(ticks), total)
        flush()
        if not ticks:
            raise FeatureError(f"{path} holds no readable frame")
        if reader.error is not None:
            log.warning("%s; using the %d ticks read before the damage", reader.error, len(ticks))
        self._save(path, ticks, truths, reader)
        self.computed += 1

    def _save(self, path: Path, ticks: list[TickFeatures], truths: list, reader) -> None:

        n = len(ticks)
        common = stack_common(ticks)
        for name, cache in self.caches.items():
            arrays = {
                "z_top": _stack_f16([t.z_top[name] for t in ticks]),
                "z_wrist": _stack_f16([t.z_wrist[name] for t in ticks]),
                **common,
            }
            meta = {
                "format": CACHE_FORMAT,
                "source": str(Path(path).resolve()),
                "encoder": cache.spec.to_dict(),
                "stride": self.stride,
                "n_frames": n,
                "arms": list(ARMS),
                "episode": reader.meta,
                "damaged": str(reader.error) if reader.error else None,
            }
            cache._save(cache.entry_dir(path), arrays, meta)
        H = max(t.chunk.shape[1] for t in ticks)
        chunk = np.zeros((n, len(ARMS), H, JOINT_DIM), np.float16)
        for k, t in enumerate(ticks):
            chunk[k, :, : t.chunk.shape[1]] = t.chunk
        gt_class = np.full((n, len(ARMS)), "", dtype="<U4")
        gt_present = np.zeros((n, len(ARMS)), bool)
        gt_in = np.zeros((n, len(ARMS)), bool)
        for k, tr in enumerate(truths):
            if tr is None:
                continue
            for i, arm in enumerate(ARMS):
                at = tr.arms[arm]
                gt_class[k, i] = at.event_class or ""
                gt_present[k, i] = bool(at.event_present)
                gt_in[k, i] = bool(at.in_corridor)
        extra = {
            "S": _stack_f16([t.S for t in ticks]),
            "P": _stack_f16([t.P for t in ticks]),
            "effort": np.stack([t.effort for t in ticks]).astype(np.float32),
            "chunk": chunk,
            "ends": _trim_ends(np.stack([t.ends for t in ticks]).astype(np.float32)),
            "gt_class": gt_class,
            "gt_present": gt_present,
            "gt_in_corridor": gt_in,
        }
        embs = [t.policy_emb for t in ticks]
        have = [e for e in embs if e is not None]
        valid_have = all(e is not None for e, t in zip(embs, ticks, strict=True) if t.valid)
        if have and valid_have and len({e.shape for e in have}) == 1:
            zero = np.zeros_like(have[0])
            extra["policy_emb"] = np.stack([zero if e is None else e for e in embs]).astype(
                np.float32
            )
        d = self._extra_dir(path)
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = d.with_name(f"{d.name}.part{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        for k, v in extra.items():
            np.save(tmp / f"{k}.npy", v, allow_pickle=False)
        meta = {
            "format": FEATURE_FORMAT,
            "source": str(Path(path).resolve()),
            "n_ticks": n,
            "stride": self.stride,
            "episode": reader.meta,
            "damaged": str(reader.error) if reader.error else None,
            "has_truth": any(t is not None for t in truths),
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1, default=str))
        shutil.rmtree(d, ignore_errors=True)
        os.replace(tmp, d)

    def ensure(
        self,
        paths: Sequence[Path],
        *,
        workers: int = DEFAULTS.workers,
        progress: Callable[[str, int, int], None] | None = None,
    ) -> int:
        """Compute the features of every recording not cached yet (``workers`` processes, one
        torch thread each). Returns how many were computed."""
        todo = [Path(p) for p in paths if not self.cached(Path(p))]
        done = 0
        if progress:
            progress("features", 0, len(todo))
        if not todo:
            return 0
        if workers <= 1 or len(todo) == 1:
            for p in todo:
                self.compute(p)
                done += 1
                if progress:
                    progress("features", done, len(todo))
            return done
        args = (
            str(self.dir),
            self.cell.to_dict(),
            self.encoder_names,
            self.stride,
            self.geometry,
            self.wrist_size,
        )
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=spawn_context(), initializer=_worker_init, initargs=args
        ) as pool:
            futs = {pool.submit(_worker_compute, str(p)): p for p in todo}
            for fut in as_completed(futs):
                fut.result()  # a worker's failure is this run's failure, with its traceback
                done += 1
                if progress:
                    progress("features", done, len(todo))
        return done


def spawn_context():
    """Worker processes are *spawned*: a forked child inherits the parent's OpenMP thread pool
    and can hang in its first multi-threaded torch call."""

    return multiprocessing.get_context("spawn")


_WORKER: FeatureStore | None = None


def _worker_init(cache_dir, cell_dict, encoders, stride, geometry, wrist_size) -> None:
    global _WORKER

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    _WORKER = FeatureStore(
        cache_dir,
        CellConfig.from_dict(cell_dict),
        encoders,
        stride=stride,
        geometry=geometry,
        wrist_size=wrist_size,
    )


def _worker_compute(path: str) -> str:
    assert _WORKER is not None
    _WORKER.compute(Path(path))
    return path


__all__ = [
    "BENCH_ENCODERS",
    "TickTruth",
    "spawn_context",
    "stack_common",
    "EpisodeFeatures",
    "FeatureError",
    "FeatureExtractor",
    "FeatureStore",
    "GeometrySettings",
    "TickFeatures",
]
