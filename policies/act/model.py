"""The ACT-style CVAE (Zhao et al. 2023, "Learning Fine-Grained Bimanual Manipulation with
Low-Cost Hardware"), sized for a 2-core CPU.

As in ACT, a conditional VAE over action chunks:

- **Encoder** q(z | s, a_{t:t+H}) (training only): a transformer over ``[CLS, state, action
  tokens]``; the CLS output gives the posterior mean and log-variance of ``z`` (``latent``-d).
- **Decoder** p(a_{t:t+H} | images, s, z): a transformer encoder over the observation tokens —
  the frozen image features of each view (``grid`` × ``grid`` tokens per view, each a linear map
  of the backbone's feature vector plus a learned position and view embedding), one token for
  the joint state, one for ``z`` — and a transformer decoder whose learned queries read them
  and emit the chunk.

Two choices differ from ACT's GPU recipe, for training time on a CPU (docs/act_policy.md):

- The image backbone is frozen and its features are precomputed once per demo frame (ACT
  fine-tunes a ResNet-18); the tokens are the backbone's 16×16 grid average-pooled to 8×8.
- The decoder has ``queries`` chunk tokens, each emitting ``horizon // queries`` consecutive
  rows (ACT: one query per row), and the encoder groups the action chunk the same way: 5× fewer
  decoder tokens for the same H = 100-row chunk.

The loss is ACT's: L1 between the predicted and demonstrated chunk (normalised units) plus
``beta`` × KL(q(z | ·) ‖ N(0, I)). At run time ``z = 0`` (the prior mean) gives the chunk and
samples ``z ~ N(0, I)`` give alternative chunks.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from patchmon.contracts import CHUNK_HORIZON, JOINT_DIM
from patchmon.errors import ConfigError

VIEWS = ("top", "wrist")
"""The cameras a policy sees: the cell's top view and its own arm's wrist view."""


@dataclass(frozen=True)
class ACTConfig:
    """The network's shape (stored in every checkpoint; a checkpoint rebuilds its own model)."""

    horizon: int = CHUNK_HORIZON
    action_dim: int = JOINT_DIM
    state_dim: int = JOINT_DIM
    feat_channels: int = 112
    """Channels of the frozen backbone's features (EfficientNet-Lite0 at stride 16: 112)."""
    grid: int = 8
    """Tokens per view side (the backbone's 16×16 grid pooled to grid × grid)."""
    views: tuple[str, ...] = VIEWS
    d_model: int = 128
    heads: int = 4
    ff: int = 256
    enc_layers: int = 0
    """Self-attention layers over the observation tokens before the decoder (0: the decoder's
    cross-attention reads the tokens directly, 2.6× cheaper per step on this CPU)."""
    dec_layers: int = 3
    cvae_layers: int = 2
    latent: int = 16
    queries: int = 20
    """Chunk tokens of the decoder; each emits horizon // queries rows."""
    dropout: float = 0.1

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "views":
                if not v or not all(isinstance(s, str) for s in v):
                    raise ConfigError(f"views must be camera names, got {v!r}")
            elif f.name == "dropout":
                if not 0.0 <= v < 1.0:
                    raise ConfigError(f"dropout must be in [0, 1), got {v!r}")
            else:
                least = 0 if f.name == "enc_layers" else 1
                if isinstance(v, bool) or not isinstance(v, int) or v < least:
                    raise ConfigError(
                        f"ACT config {f.name} must be a whole number ≥ {least}, got {v!r}"
                    )
        if self.horizon % self.queries:
            raise ConfigError(
                f"horizon {self.horizon} is not a multiple of queries {self.queries}: each "
                "chunk token emits the same number of rows"
            )
        if self.d_model % self.heads:
            raise ConfigError(f"d_model {self.d_model} is not divisible by heads {self.heads}")

    @property
    def rows_per_query(self) -> int:
        return self.horizon // self.queries

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["views"] = list(self.views)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ACTConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown ACT config fields {sorted(unknown)}")
        kw = dict(d)
        if "views" in kw:
            kw["views"] = tuple(kw["views"])
        return cls(**kw)


def _encoder(cfg: ACTConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(
        cfg.d_model, cfg.heads, cfg.ff, cfg.dropout, batch_first=True, norm_first=True
    )
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ACTModel(nn.Module):
    """The CVAE. Inputs are normalised (see :class:`policies.act.policy.Normalizer`):

    ``feats``: ``{view: (B, feat_channels, grid, grid)}``; ``state``: ``(B, state_dim)``;
    ``actions``: ``(B, horizon, action_dim)`` (training) or None.
    """

    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d, n_tok = cfg.d_model, cfg.grid * cfg.grid
        # observation side
        self.feat_proj = nn.Linear(cfg.feat_channels, d)
        self.view_pos = nn.Parameter(torch.randn(len(cfg.views), n_tok, d) * 0.02)
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.z_proj = nn.Linear(cfg.latent, d)
        self.extra_pos = nn.Parameter(torch.randn(2, d) * 0.02)  # state, z
        self.obs_encoder = _encoder(cfg, cfg.enc_layers) if cfg.enc_layers else None
        layer = nn.TransformerDecoderLayer(
            d, cfg.heads, cfg.ff, cfg.dropout, batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(layer, cfg.dec_layers)
        self.query = nn.Parameter(torch.randn(cfg.queries, d) * 0.02)
        self.head = nn.Linear(d, cfg.rows_per_query * cfg.action_dim)
        # posterior q(z | s, a) (training only)
        self.cls = nn.Parameter(torch.randn(1, d) * 0.02)
        self.post_state = nn.Linear(cfg.state_dim, d)
        self.post_action = nn.Linear(cfg.rows_per_query * cfg.action_dim, d)
        self.post_pos = nn.Parameter(torch.randn(cfg.queries + 2, d) * 0.02)
        self.post_encoder = _encoder(cfg, cfg.cvae_layers)
        self.post_head = nn.Linear(d, 2 * cfg.latent)

    def posterior(
        self, state: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mu, logvar)``, each ``(B, latent)``, of q(z | state, action chunk)."""
        b = state.shape[0]
        groups = actions.reshape(b, self.cfg.queries, -1)
        tokens = torch.cat(
            [
                self.cls.expand(b, 1, -1),
                self.post_state(state)[:, None],
                self.post_action(groups),
            ],
            dim=1,
        )
        out = self.post_encoder(tokens + self.post_pos)
        mu, logvar = self.post_head(out[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def memory(self, feats: dict[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        """The observation tokens without ``z``: ``(B, views · grid², d)`` image tokens and the
        state token ``(B, 1, d)`` concatenated → ``(B, n, d)``."""
        parts = []
        for k, view in enumerate(self.cfg.views):
            f = feats[view]
            tok = self.feat_proj(f.flatten(2).transpose(1, 2))  # (B, grid², d)
            parts.append(tok + self.view_pos[k])
        parts.append((self.state_proj(state) + self.extra_pos[0])[:, None])
        return torch.cat(parts, dim=1)

    def decode(self, memory: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Chunks ``(B, horizon, action_dim)`` from observation tokens ``(B, n, d)`` and
        latents ``(B, latent)``."""
        b = memory.shape[0]
        ztok = (self.z_proj(z) + self.extra_pos[1])[:, None]
        enc = torch.cat([memory, ztok], dim=1)
        if self.obs_encoder is not None:
            enc = self.obs_encoder(enc)
        out = self.decoder(self.query.expand(b, -1, -1), enc)
        return self.head(out).reshape(b, self.cfg.horizon, self.cfg.action_dim)

    def sample(
        self, memory: torch.Tensor, z: torch.Tensor, masks: DropoutMasks | None
    ) -> torch.Tensor:
        """:meth:`decode` of ``N`` latents ``z`` (N, latent) on one observation ``memory``
        (1, n, d), with the decoder's dropout drawn from ``masks`` (None: dropout off) — MC
        dropout, the policy's sampled chunks. ``(N, horizon, action_dim)``.

        The same function as ``decode(memory.expand(N, -1, -1), z)`` (in train mode with
        ``masks``: the same dropout sites and rate), computed for many draws at once: the
        cross-attention keys and values of the observation tokens, identical in every draw,
        are projected once (only the ``z`` token's differ), and the masks come from a numpy
        stream instead of ``torch.nn.functional.dropout``. 256 draws on one core of this CPU:
        149 ms instead of 460 (docs/act_policy.md)."""
        cfg = self.cfg
        if memory.shape[0] != 1:
            raise ValueError(f"sample() takes one observation (1, n, d), got {tuple(memory.shape)}")
        if self.obs_encoder is not None:  # the z token mixes into every token: no sharing
            if masks is not None:
                raise ValueError(
                    "sample() with dropout masks needs enc_layers = 0 (an observation encoder "
                    "mixes z into every token); decode in train mode instead"
                )
            return self.decode(memory.expand(len(z), -1, -1), z)
        n, d, h = z.shape[0], cfg.d_model, cfg.heads
        dh = d // h
        scale = 1.0 / math.sqrt(dh)

        def drop(t: torch.Tensor) -> torch.Tensor:
            return t if masks is None else masks.apply(t)

        ztok = self.z_proj(z) + self.extra_pos[1]  # (N, d)
        mem = memory[0]  # (M, d), shared by every draw
        x = self.query.expand(n, -1, -1)
        q_len = x.shape[1]
        for layer in self.decoder.layers:  # norm_first, as built in __init__
            sa = layer.self_attn
            y = layer.norm1(x)
            qkv = F.linear(y, sa.in_proj_weight, sa.in_proj_bias)
            qkv = qkv.view(n, q_len, 3, h, dh).permute(2, 0, 3, 1, 4)  # (3, N, h, Q, dh)
            att = torch.softmax(qkv[0] @ qkv[1].transpose(-1, -2) * scale, dim=-1)
            o = (drop(att) @ qkv[2]).transpose(1, 2).reshape(n, q_len, d)
            x = x + drop(sa.out_proj(o))

            ca = layer.multihead_attn
            wq, wk, wv = ca.in_proj_weight.chunk(3)
            bq, bk, bv = ca.in_proj_bias.chunk(3)
            q = F.linear(layer.norm2(x), wq, bq).view(n, q_len, h, dh).transpose(1, 2)
            k_mem = F.linear(mem, wk, bk).view(-1, h, dh).permute(1, 2, 0)  # (h, dh, M)
            v_mem = F.linear(mem, wv, bv).view(-1, h, dh).transpose(0, 1)  # (h, M, dh)
            k_z = F.linear(ztok, wk, bk).view(n, h, 1, dh)
            v_z = F.linear(ztok, wv, bv).view(n, h, 1, dh)
            s_mem = q.transpose(0, 1).reshape(h, n * q_len, dh) @ k_mem  # (h, N·Q, M)
            s_mem = s_mem.view(h, n, q_len, -1).transpose(0, 1)  # (N, h, Q, M)
            s_z = (q * k_z).sum(-1, keepdim=True)  # (N, h, Q, 1)
            att = drop(torch.softmax(torch.cat([s_mem, s_z], dim=-1) * scale, dim=-1))
            a_mem = att[..., :-1].transpose(0, 1).reshape(h, n * q_len, -1)
            o = (a_mem @ v_mem).view(h, n, q_len, dh).transpose(0, 1) + att[..., -1:] * v_z
            x = x + drop(ca.out_proj(o.transpose(1, 2).reshape(n, q_len, d)))

            y = layer.norm3(x)
            x = x + drop(layer.linear2(drop(layer.activation(layer.linear1(y)))))
        return self.head(x).reshape(n, cfg.horizon, cfg.action_dim)

    def forward(
        self,
        feats: dict[str, torch.Tensor],
        state: torch.Tensor,
        actions: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Training (``actions`` given): ``z`` drawn from the posterior (reparameterised);
        otherwise ``z = 0``. Returns ``(chunk, mu, logvar)`` (mu, logvar None without actions)."""
        mem = self.memory(feats, state)
        if actions is None:
            z = torch.zeros(state.shape[0], self.cfg.latent, dtype=state.dtype)
            return self.decode(mem, z), None, None
        mu, logvar = self.posterior(state, actions)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        return self.decode(mem, z), mu, logvar


class DropoutMasks:
    """Dropout at rate ``p`` with masks from a seeded numpy stream (PCG64): each element is
    kept when a 16-bit word of the stream is ≥ round(p · 2¹⁶) and scaled by 1 / (1 − p), so the
    rate is ``p`` to 1e-5 (0.1 → 0.100006). Five times cheaper here than
    ``torch.nn.functional.dropout``, and it leaves torch's global RNG as it was."""

    def __init__(self, p: float, seed: int) -> None:
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout rate must be in [0, 1), got {p!r}")
        self.p = float(p)
        self._threshold = int(round(self.p * 65536))
        self._scale = 1.0 / (1.0 - self.p)
        self._bits = np.random.default_rng(int(seed)).bit_generator

    def apply(self, t: torch.Tensor) -> torch.Tensor:
        if not self._threshold:
            return t
        n = t.numel()
        words = self._bits.random_raw(-(-n // 4)).view(np.uint16)[:n]
        keep = torch.from_numpy(words >= self._threshold).view(t.shape)
        return t * keep * self._scale


def cvae_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mu: torch.Tensor,
    logvar: torch.Tensor,
    beta: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """ACT's objective: mean L1 over the chunk plus ``beta`` × KL(q ‖ N(0, I)) (summed over the
    latent dimensions, averaged over the batch). Returns the loss and its parts."""
    l1 = (pred - target).abs().mean()
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()
    return l1 + beta * kl, {"l1": l1.item(), "kl": kl.item()}


__all__ = ["VIEWS", "ACTConfig", "ACTModel", "DropoutMasks", "cvae_loss"]
