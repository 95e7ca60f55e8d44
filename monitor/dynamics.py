"""Robot-conditioned latent dynamics F_θ (paper eq. 2); its innovation e_t (eq. 3) is
:func:`monitor.equations.innovation`.

Eq. 2: ``(μ_t, σ_t) = F_θ(b_{t-K:t-1}, z^wrist_{t-K:t}, q_t, U_t)``, a lightweight spatial ConvNet
that predicts a diagonal Gaussian over the current top-view latent. The architecture follows the
appendix "PATCH Implementation Details" (defaults of :class:`DynamicsConfig` = :meth:`paper`):

- inputs: ``L = 4`` previous top beliefs ``b_{t-4..t-1}`` ``(L, C, h, w)``, ``L = 4`` wrist
  latents ``z^wrist_{t-3..t}`` ``(L, C, h, w)`` of the monitored arm, five robot states
  ``(5, 14)`` (both arms' 7-D ``q`` at ticks ``t-4..t``, left then right) and this arm's four
  most recent actions ``(4, 7)`` (the chunk rows executed at ticks ``t-3..t``);
- a context MLP maps the 5·14 + 4·7 = 98-d proprioceptive-action history to 64 channels,
  broadcast over the 16×16 grid;
- the 4·128 + 4·128 + 64 = 1088-channel tensor → 1×1 conv → two 3×3 convs → four residual
  blocks (two 3×3 convs each, GroupNorm + ReLU, pre-activation) with 256 hidden channels;
- two 1×1 heads predict Δ and log σ; delta prediction ``μ_t = b_{t-1} + Δ_θ(·)`` (the paper
  writes ``z^top_{t-1}``; in D_train the belief equals the observed latent).

``log σ`` is bounded smoothly to ``[log_sigma_min, log_sigma_max]`` (default [-5, 3]) by a
scaled sigmoid, offset so that a zero head output gives ``log σ = 0``. The Δ head starts at
zero, so an untrained model predicts persistence (``μ = b_{t-1}``).

State and action inputs are standardised with per-dimension statistics stored as buffers in
the model (:meth:`LatentDynamics.set_normalization`, from D_train), then clipped to ±10, so
radians, metres and N·m scales do not matter. "Ticks" are monitor ticks: with a frame stride
k, the histories are every k-th recorded frame.

**The per-tick call runs on ONNX Runtime** (``runtime="onnx"``, the ``encoder_runtime``
setting): a forward in inference mode, in eval mode, on one window (batch 1 — the monitor's
tick) runs a graph exported in memory from this very module, re-exported whenever its weights
change (:mod:`monitor.onnxrt`); the outputs equal the torch path to ≈1e-6, and it is faster
per call (docs/benchmark.md, "Implementation choices"). Training, validation and calibration
(gradients, or batches of windows) always run in PyTorch, like ``nn.MultiheadAttention``'s
inference fast path.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from monitor.onnxrt import RUNTIMES, OrtModule, check_runtime
from patchmon.settings import get_settings

INPUT_CLIP = 10.0
"""Standardised state/action inputs are clipped to ±INPUT_CLIP."""
STD_FLOOR = 1e-3
"""Smallest per-dimension std used to standardise (a joint that never moved in D_train)."""


@dataclass(frozen=True)
class DynamicsConfig:
    """Shape and width of F_θ. Defaults are the paper's (:meth:`paper`); :meth:`light` is a
    CPU-sized variant (hidden 64, two residual blocks; docs/benchmark.md, "Implementation
    choices")."""

    channels: int = 128
    grid: int = 16
    L: int = 4
    n_states: int = 5
    state_dim: int = 14
    n_actions: int = 4
    action_dim: int = 7
    ctx_channels: int = 64
    ctx_hidden: int = 128
    hidden: int = 256
    n_res: int = 4
    groups: int = 8
    """GroupNorm groups (reduced to a divisor of ``hidden`` when needed)."""
    log_sigma_min: float = -5.0
    log_sigma_max: float = 3.0

    @classmethod
    def paper(cls, **overrides: Any) -> DynamicsConfig:
        return replace(cls(), **overrides)

    @classmethod
    def light(cls, **overrides: Any) -> DynamicsConfig:
        return replace(cls(hidden=64, n_res=2), **overrides)

    @property
    def ctx_in(self) -> int:
        """Context MLP input: ``n_states·state_dim + n_actions·action_dim`` (98)."""
        return self.n_states * self.state_dim + self.n_actions * self.action_dim

    @property
    def in_channels(self) -> int:
        """Input of the first 1×1 conv: ``2·L·C + ctx_channels`` (1088)."""
        return 2 * self.L * self.channels + self.ctx_channels

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DynamicsConfig:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


def _groups(channels: int, wanted: int) -> int:
    g = max(1, min(wanted, channels))
    while channels % g:
        g -= 1
    return g


class ResBlock(nn.Module):
    """Pre-activation residual block: ``x + conv3(relu(gn(conv3(relu(gn(x))))))``."""

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        g = _groups(channels, groups)
        self.body = nn.Sequential(
            nn.GroupNorm(g, channels),
            nn.ReLU(inplace=False),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.GroupNorm(g, channels),
            nn.ReLU(inplace=False),
            nn.Conv2d(channels, channels, 3, padding=1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class LatentDynamics(nn.Module):
    """F_θ: ``forward(b_hist, zw_hist, states, actions) -> (mu, log_sigma)``, each
    ``(B, C, h, w)``; ``mu = b_hist[:, -1] + Δ``.

    ``b_hist`` ``(B, L, C, h, w)``: beliefs ``b_{t-L..t-1}`` (oldest first); ``zw_hist``
    ``(B, L, C, h, w)``: this arm's wrist latents ``z^wrist_{t-L+1..t}``; ``states``
    ``(B, n_states, state_dim)``: ``[q_left, q_right]`` at ``t-n_states+1..t``; ``actions``
    ``(B, n_actions, action_dim)``: executed actions at ``t-n_actions+1..t``.
    """

    _INPUTS = ("b_hist", "zw_hist", "states", "actions")

    def __init__(self, config: DynamicsConfig | None = None, *, runtime: str | None = None) -> None:
        super().__init__()
        cfg = config or DynamicsConfig.paper()
        self.config = cfg
        self.runtime = runtime if runtime is not None else get_settings().encoder_runtime
        """``"onnx"``: the per-tick call runs on ONNX Runtime (module docstring); ``"torch"``."""
        if self.runtime not in RUNTIMES:
            raise ValueError(f"unknown runtime {self.runtime!r}; choose one of {RUNTIMES}")
        self._ort: OrtModule | None = None
        self._ort_key: tuple = ()
        self._tensors: tuple[torch.Tensor, ...] | None = None
        self.ctx_mlp = nn.Sequential(
            nn.Linear(cfg.ctx_in, cfg.ctx_hidden),
            nn.ReLU(),
            nn.Linear(cfg.ctx_hidden, cfg.ctx_channels),
        )
        g = _groups(cfg.hidden, cfg.groups)
        self.stem = nn.Sequential(
            nn.Conv2d(cfg.in_channels, cfg.hidden, 1),
            nn.GroupNorm(g, cfg.hidden),
            nn.ReLU(),
            nn.Conv2d(cfg.hidden, cfg.hidden, 3, padding=1),
            nn.GroupNorm(g, cfg.hidden),
            nn.ReLU(),
            nn.Conv2d(cfg.hidden, cfg.hidden, 3, padding=1),
        )
        self.res = nn.Sequential(*[ResBlock(cfg.hidden, cfg.groups) for _ in range(cfg.n_res)])
        self.head_norm = nn.Sequential(nn.GroupNorm(g, cfg.hidden), nn.ReLU())
        self.delta_head = nn.Conv2d(cfg.hidden, cfg.channels, 1)
        self.log_sigma_head = nn.Conv2d(cfg.hidden, cfg.channels, 1)
        nn.init.zeros_(self.delta_head.weight)
        nn.init.zeros_(self.delta_head.bias)
        nn.init.normal_(self.log_sigma_head.weight, std=1e-3)
        nn.init.zeros_(self.log_sigma_head.bias)
        lo, hi = cfg.log_sigma_min, cfg.log_sigma_max
        if not lo < 0.0 < hi:
            raise ValueError(f"log σ range [{lo}, {hi}] must contain 0")
        self._ls_offset = math.log(-lo / hi)  # sigmoid(offset) = -lo / (hi - lo)
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))

    # ------------------------------------------------------------------ normalisation
    def set_normalization(
        self, states: npt.ArrayLike | torch.Tensor, actions: npt.ArrayLike | torch.Tensor
    ) -> None:
        """Set the input statistics from training data: ``states`` ``(..., state_dim)``,
        ``actions`` ``(..., action_dim)`` (any leading shape; NaN rows are ignored)."""
        cfg = self.config
        for name, data, dim in (
            ("state", states, cfg.state_dim),
            ("action", actions, cfg.action_dim),
        ):
            x = np.asarray(data, dtype=np.float64).reshape(-1, dim)
            x = x[np.all(np.isfinite(x), axis=1)]
            if len(x) == 0:
                raise ValueError(f"no finite {name} rows to compute the normalisation from")
            getattr(self, f"{name}_mean").copy_(torch.from_numpy(x.mean(0)).float())
            std = np.maximum(x.std(0), STD_FLOOR)
            getattr(self, f"{name}_std").copy_(torch.from_numpy(std).float())

    def normalization(self) -> dict[str, list[float]]:
        return {
            k: getattr(self, k).tolist()
            for k in ("state_mean", "state_std", "action_mean", "action_std")
        }

    def context(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``(B, n_states, state_dim)``, ``(B, n_actions, action_dim)`` → ``(B, ctx_channels)``."""
        s = ((states - self.state_mean) / self.state_std).clamp(-INPUT_CLIP, INPUT_CLIP)
        a = ((actions - self.action_mean) / self.action_std).clamp(-INPUT_CLIP, INPUT_CLIP)
        x = torch.cat([s.flatten(1), a.flatten(1)], dim=1)
        return self.ctx_mlp(x)

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        b_hist: torch.Tensor,
        zw_hist: torch.Tensor,
        states: torch.Tensor,
        actions: torch.Tensor,
        *,
        threads: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(μ, log σ)``; ``threads``: intra-op threads of the ONNX Runtime call (default
        torch's count; the torch path runs on torch's own setting)."""
        self._check_inputs(b_hist, zw_hist, states, actions)
        if (
            self.runtime != "torch"
            and len(b_hist) == 1
            and not self.training
            and torch.is_inference_mode_enabled()
            and (key := self._weights_key()) is not None
        ):
            mu, log_sigma = self._onnx(key).run(b_hist, zw_hist, states, actions, threads=threads)
            return torch.from_numpy(mu), torch.from_numpy(log_sigma)
        return self._forward(b_hist, zw_hist, states, actions)

    def _weights_key(self) -> tuple | None:
        """Which weights the module holds now: each tensor's storage and write counter (None
        when a weight is an inference tensor, which keeps no counter: then torch runs). The
        tensor list is kept between ticks (walking the module tree took 1 ms a call); a
        ``load_state_dict``, an optimiser step or ``.to()`` writes into the same tensors (a
        parameter replaced by a new object is not seen: load weights, do not swap tensors)."""
        if self._tensors is None:
            self._tensors = (*self.parameters(), *self.buffers())
        if any(t.is_inference() for t in self._tensors):
            return None
        return tuple((t.data_ptr(), t._version) for t in self._tensors)

    def _onnx(self, key: tuple) -> OrtModule:
        """The exported graph of this module's weights ``key`` (re-exported when any weight or
        buffer was written since: ``load_state_dict``, an optimiser step, new statistics)."""
        if self._ort is None or key != self._ort_key:
            check_runtime(self.runtime)
            self._ort = OrtModule(self._export_args, self._INPUTS, ("mu", "log_sigma"))
            self._ort_key = key
        return self._ort

    def _export_args(self) -> tuple[nn.Module, tuple[torch.Tensor, ...]]:
        cfg = self.config
        hist = (1, cfg.L, cfg.channels, cfg.grid, cfg.grid)
        example = (
            torch.zeros(hist),
            torch.zeros(hist),
            torch.zeros(1, cfg.n_states, cfg.state_dim),
            torch.zeros(1, cfg.n_actions, cfg.action_dim),
        )
        return _TorchForward(self).eval(), example

    def __getstate__(self) -> dict[str, Any]:
        """Copies drop the exported graph (a copy's weights are other tensors)."""
        state = dict(super().__getstate__())
        state["_ort"], state["_ort_key"], state["_tensors"] = None, (), None
        return state

    def _check_inputs(
        self,
        b_hist: torch.Tensor,
        zw_hist: torch.Tensor,
        states: torch.Tensor,
        actions: torch.Tensor,
    ) -> None:
        cfg = self.config
        expect = (cfg.L, cfg.channels, cfg.grid, cfg.grid)
        if tuple(b_hist.shape[1:]) != expect or tuple(zw_hist.shape[1:]) != expect:
            raise ValueError(
                f"b_hist and zw_hist must be (B, {', '.join(map(str, expect))}); got "
                f"{tuple(b_hist.shape)} and {tuple(zw_hist.shape)}"
            )
        if tuple(states.shape[1:]) != (cfg.n_states, cfg.state_dim):
            raise ValueError(
                f"states must be (B, {cfg.n_states}, {cfg.state_dim}), got {tuple(states.shape)}"
            )
        if tuple(actions.shape[1:]) != (cfg.n_actions, cfg.action_dim):
            raise ValueError(
                f"actions must be (B, {cfg.n_actions}, {cfg.action_dim}), "
                f"got {tuple(actions.shape)}"
            )

    def _forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The PyTorch forward of ``(b_hist, zw_hist, states, actions)`` (training, batches,
        the reference of the exported graph)."""
        b_hist, zw_hist, states, actions = inputs
        cfg = self.config
        ctx = self.context(states, actions)[:, :, None, None].expand(-1, -1, cfg.grid, cfg.grid)
        x = torch.cat([b_hist.flatten(1, 2), zw_hist.flatten(1, 2), ctx], dim=1)
        h = self.head_norm(self.res(self.stem(x)))
        mu = b_hist[:, -1] + self.delta_head(h)
        lo, hi = cfg.log_sigma_min, cfg.log_sigma_max
        log_sigma = lo + (hi - lo) * torch.sigmoid(self.log_sigma_head(h) + self._ls_offset)
        return mu, log_sigma


class _TorchForward(nn.Module):
    """:meth:`LatentDynamics._forward` as a module's forward (what is exported)."""

    def __init__(self, model: LatentDynamics) -> None:
        super().__init__()
        self.model = model

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model._forward(*inputs)


__all__ = [
    "DynamicsConfig",
    "LatentDynamics",
    "ResBlock",
]
