"""The learned ACT-style policy: network shapes, training on real (tiny) demonstrations, the
checkpoint and its damage, resuming a run, and the ChunkPolicy behaviour (re-plan every k,
pause/resume mid-chunk without reset, bad input → PolicyError)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from patchmon.contracts import CHUNK_HORIZON, ArmState
from patchmon.errors import CheckpointError, ConfigError, DatasetError
from patchmon.policy import ChunkPolicy, PolicyError
from policies.act.demos import CACHE_DIR, Demo, load_demos, pool_features
from policies.act.model import ACTConfig, ACTModel, DropoutMasks, cvae_loss
from policies.act.policy import ACTPolicy, FeatureCache, load_checkpoint, save_checkpoint
from policies.act.train import Samples, TrainConfig, evaluate, train_policy, train_state_path
from tests.policies.act.conftest import EVERY, TINY


def _state(q) -> ArmState:
    return ArmState(np.asarray(q, dtype=np.float64), np.zeros(7), 0.0)


def _images(tiny_data, k: int = 0):
    """Real images of the tiny dataset's first episode at frame k (top + right wrist)."""
    from patchmon.recording import RecordingReader

    path = sorted((tiny_data / "train").glob("*.mcap"))[0]
    for i, rec in enumerate(RecordingReader(path).frames()):
        if i == k:
            return {"top": rec.frame.top, "wrist": rec.frame.wrist["right"]}, rec.frame.arms[
                "right"
            ]
    raise AssertionError("frame not found")


# --------------------------------------------------------------------------- network


def test_network_shapes_training_and_run_time():
    model = ACTModel(TINY)
    b = 3
    feats = {v: torch.randn(b, TINY.feat_channels, TINY.grid, TINY.grid) for v in TINY.views}
    state, actions = torch.randn(b, 7), torch.randn(b, CHUNK_HORIZON, 7)
    pred, mu, logvar = model(feats, state, actions)
    assert pred.shape == (b, CHUNK_HORIZON, 7)
    assert mu.shape == logvar.shape == (b, TINY.latent)
    loss, parts = cvae_loss(pred, actions, mu, logvar, beta=10.0)
    assert loss.ndim == 0 and parts["kl"] >= 0 and parts["l1"] > 0
    run, none_mu, _ = model.eval()(feats, state)
    assert run.shape == (b, CHUNK_HORIZON, 7) and none_mu is None
    # the same memory decodes several latents at once (the samples of one re-plan)
    mem = model.memory({v: f[:1] for v, f in feats.items()}, state[:1]).expand(5, -1, -1)
    z = torch.randn(5, TINY.latent)
    assert model.decode(mem, z).shape == (5, CHUNK_HORIZON, 7)


def test_batched_draws_are_the_decoder_with_shared_observation_tokens():
    """``sample`` is ``decode`` of many latents on one observation: exactly so with dropout
    off, and with MC dropout the same distribution as torch's train-mode decoder (mean and
    spread of 2048 draws per output), at the dropout rate asked for."""
    torch.manual_seed(0)
    model = ACTModel(ACTConfig(grid=2, d_model=32, heads=4, ff=64, dec_layers=2)).eval()
    feats = {v: torch.randn(1, 112, 2, 2) for v in model.cfg.views}
    mem = model.memory(feats, torch.randn(1, 7))
    z = torch.randn(2048, model.cfg.latent)
    with torch.inference_mode():
        exact = model.decode(mem.expand(len(z), -1, -1), z)
        assert torch.allclose(model.sample(mem, z, None), exact, atol=1e-5)
        model.train()
        ref = model.decode(mem.expand(len(z), -1, -1), z)
        model.eval()
        ours = model.sample(mem, z, DropoutMasks(model.cfg.dropout, seed=5))
    assert not torch.allclose(ours, exact, atol=1e-3), "dropout is on"
    se = ref.std(0) / np.sqrt(len(z))
    assert ((ours.mean(0) - ref.mean(0)).abs() < 5 * se + 1e-4).float().mean() > 0.99
    ratio = (ours.std(0) / ref.std(0)).median().item()
    assert 0.95 < ratio < 1.05, ratio
    # the masks: rate p, kept elements scaled by 1 / (1 − p), repeatable per seed
    out = DropoutMasks(0.1, seed=1).apply(torch.ones(200_000))
    assert abs((out == 0).float().mean().item() - 0.1) < 0.003
    assert torch.allclose(out[out != 0], torch.tensor(1 / 0.9))
    assert torch.equal(out, DropoutMasks(0.1, seed=1).apply(torch.ones(200_000)))
    assert torch.equal(DropoutMasks(0.0, seed=1).apply(torch.ones(3)), torch.ones(3))
    with pytest.raises(ValueError, match="one observation"):
        model.sample(mem.expand(2, -1, -1), z[:2], None)


def test_network_config_is_checked():
    with pytest.raises(ConfigError, match="multiple of queries"):
        ACTConfig(queries=30)
    with pytest.raises(ConfigError, match="divisible by heads"):
        ACTConfig(d_model=30, heads=4)
    with pytest.raises(ConfigError, match="latent"):
        ACTConfig(latent=0)
    assert ACTConfig.from_dict(TINY.to_dict()) == TINY
    with pytest.raises(ConfigError, match="unknown"):
        ACTConfig.from_dict({**TINY.to_dict(), "layers": 3})


def test_features_pool_by_block_average():
    raw = np.arange(2 * 3 * 16 * 16, dtype=np.float32).reshape(2, 3, 16, 16)
    pooled = pool_features(raw, 8)
    assert pooled.shape == (2, 3, 8, 8)
    assert pooled[1, 2, 3, 4] == pytest.approx(raw[1, 2, 6:8, 8:10].mean())
    with pytest.raises(DatasetError):
        pool_features(raw, 5)


# --------------------------------------------------------------------------- demonstrations


def test_demos_come_from_the_recordings_and_are_cached_once(tiny_data, tiny_demos, encoder):
    assert len(tiny_demos) == 2
    d = tiny_demos[0]
    t = len(d.q)
    assert t == 45 and d.actions.shape == (45, 7)
    assert list(d.idx) == list(range(0, 45, EVERY))
    assert d.feats["top"].shape == (len(d.idx), 112, 8, 8) and d.feats["top"].dtype == np.float16
    assert not np.array_equal(d.feats["top"], d.feats["wrist"])
    cache = sorted((tiny_data / CACHE_DIR).glob("*.npz"))
    assert len(cache) == 2
    mtimes = [p.stat().st_mtime_ns for p in cache]
    again = load_demos(tiny_data, "right", encoder, every=EVERY, successful_only=False)
    assert [p.stat().st_mtime_ns for p in cache] == mtimes, "the cache must be reused"
    np.testing.assert_array_equal(again[0].feats["wrist"], d.feats["wrist"])
    # the clean episodes are too short to succeed: without successful_only there is nothing
    with pytest.raises(DatasetError, match="no clean episode"):
        load_demos(tiny_data, "right", encoder, every=EVERY)


def test_a_damaged_feature_cache_is_recomputed(tiny_data, tiny_demos, encoder):
    cache = sorted((tiny_data / CACHE_DIR).glob("*.npz"))[1]
    cache.write_bytes(b"not an npz")
    again = load_demos(tiny_data, "right", encoder, every=EVERY, successful_only=False)
    np.testing.assert_array_equal(again[1].feats["top"], tiny_demos[1].feats["top"])


def test_demo_chunks_are_the_actions_sent_from_each_frame_on():
    acts = np.arange(10 * 7, dtype=np.float32).reshape(10, 7)
    d = Demo("e", acts.copy(), acts, np.array([0, 4, 8]), {})
    ch = d.chunks(5)
    np.testing.assert_array_equal(ch[1], acts[4:9])
    np.testing.assert_array_equal(ch[2], acts[[8, 9, 9, 9, 9]])  # the arm rests at the end


# --------------------------------------------------------------------------- training


def test_chunks_are_learned_relative_to_the_state_they_are_planned_from(tiny_demos):
    from policies.act.policy import Normalizer

    data = Samples.of(tiny_demos, TINY.horizon, TINY.views)
    feats = {v: f.numpy() for v, f in data.feats.items()}
    for relative in (True, False):
        norm = Normalizer.fit(data.state.numpy(), data.chunk.numpy(), feats, relative=relative)
        q, chunk = data.state[:4], data.chunk[:4]
        target = norm.chunk(chunk, q)
        torch.testing.assert_close(norm.unchunk(target, q), chunk, atol=1e-5, rtol=0)
        # the same targets planned from another state: absolute targets do not move
        moved = norm.unchunk(target, q + 0.1)
        assert torch.allclose(moved - chunk, torch.tensor(0.1 if relative else 0.0), atol=1e-5)


def test_a_training_step_lowers_the_loss_on_real_demos(tiny_demos):
    torch.manual_seed(0)
    from policies.act.policy import Normalizer

    data = Samples.of(tiny_demos, TINY.horizon, TINY.views)
    norm = Normalizer.fit(
        data.state.numpy(), data.chunk.numpy(), {v: f.numpy() for v, f in data.feats.items()}
    )
    model = ACTModel(TINY)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    before = evaluate(model, data, norm)
    for _ in range(40):
        feats, state, target = data.batch(torch.arange(len(data)), norm)
        pred, mu, logvar = model(feats, state, target)
        loss, _ = cvae_loss(pred, target, mu, logvar, beta=10.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = evaluate(model, data, norm)
    assert after < 0.7 * before, (before, after)


def test_training_writes_a_checkpoint_with_its_record(tiny_ckpt, encoder):
    ck, out = tiny_ckpt
    assert out.exists() and train_state_path(out).exists()
    assert ck.policy_id == "act_learned_towel_v1" and ck.arm == "right" and ck.task == "towel"
    m = ck.meta
    assert m["step"] == 20 and [h["step"] for h in m["history"]] == [10, 20]
    assert all(np.isfinite(h["val"]) for h in m["history"])
    assert m["cpu_s"] > 0 and m["wall_s"] > 0 and len(m["load_avg"]) == 2
    assert m["train_demos"] == 1 and m["val_demos"] == 1
    assert ck.encoder["name"] == encoder.spec().name


def test_checkpoint_round_trip_gives_the_same_chunks(tiny_ckpt, tiny_data, encoder, tmp_path):
    ck, out = tiny_ckpt
    loaded = load_checkpoint(out)
    assert loaded.config == TINY and loaded.policy_id == ck.policy_id
    for a, b in zip(
        ck.model.state_dict().values(), loaded.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    images, state = _images(tiny_data)
    chunks = []
    for c in (ck, loaded):
        pol = ACTPolicy(c, encoder, n_samples=3, seed=5)
        pol.reset(state)
        pol.observe(images)
        ctx = pol.step(state)
        chunks.append((ctx.chunk, ctx.samples))
    np.testing.assert_array_equal(chunks[0][0], chunks[1][0])
    np.testing.assert_array_equal(chunks[0][1], chunks[1][1])
    copy = tmp_path / "copy.pt"
    save_checkpoint(loaded, copy)
    assert load_checkpoint(copy).meta["step"] == 20


def test_a_damaged_checkpoint_is_refused_with_the_fix(tiny_ckpt, tmp_path):
    _, out = tiny_ckpt
    raw = out.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="damaged.*train-policy"):
        load_checkpoint(cut)
    # one weight changed inside an intact file: the digest catches it
    blob = torch.load(out, weights_only=True)
    key = next(iter(blob["model"]))
    blob["model"][key] = blob["model"][key] + 1e-3
    flipped = tmp_path / "flipped.pt"
    torch.save(blob, flipped)
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(flipped)
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "patchmon.patch", "x": 1}, foreign)
    with pytest.raises(CheckpointError, match="not an ACT policy checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_resume_continues_exactly_where_the_run_stopped(tiny_demos, encoder, tmp_path):
    cfg = dict(batch_size=8, eval_every=5, warmup=2)
    full = train_policy(
        tiny_demos, task="towel", arm="right", encoder=encoder, out=tmp_path / "full.pt",
        model_cfg=TINY, cfg=TrainConfig(steps=10, **cfg),
    )  # fmt: skip
    part = tmp_path / "part.pt"

    def interrupt(step, n, figures):
        if step == 7:  # Ctrl-C two steps after the write at step 5
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_policy(
            tiny_demos, task="towel", arm="right", encoder=encoder, out=part,
            model_cfg=TINY, cfg=TrainConfig(steps=10, **cfg), progress=interrupt,
        )  # fmt: skip
    assert load_checkpoint(part).meta["step"] == 5
    resumed = train_policy(
        tiny_demos, task="towel", arm="right", encoder=encoder, out=part,
        model_cfg=TINY, cfg=TrainConfig(steps=10, **cfg), resume=True,
    )  # fmt: skip
    assert resumed.meta["step"] == 10
    assert [h["step"] for h in resumed.meta["history"]] == [5, 10]
    for a, b in zip(
        full.model.state_dict().values(), resumed.model.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(a, b)
    with pytest.raises(ConfigError, match="cannot resume"):
        train_policy(
            tiny_demos, task="cup_rack", arm="left", encoder=encoder, out=part,
            model_cfg=TINY, cfg=TrainConfig(steps=12, **cfg), resume=True,
        )  # fmt: skip
    with pytest.raises(CheckpointError, match="nothing to resume"):
        train_policy(
            tiny_demos, task="towel", arm="right", encoder=encoder, out=tmp_path / "new.pt",
            model_cfg=TINY, cfg=TrainConfig(steps=12, **cfg), resume=True,
        )  # fmt: skip


# --------------------------------------------------------------------------- the policy


def test_policy_replans_every_k_and_samples_alternatives(tiny_ckpt, tiny_data, encoder):
    ck, _ = tiny_ckpt
    pol = ACTPolicy(ck, encoder, replan_every=4, n_samples=4, seed=1)
    assert isinstance(pol, ChunkPolicy)
    images, state = _images(tiny_data)
    pol.reset(state)
    steps, chunks = [], []
    for _ in range(9):
        pol.observe(images)
        ctx = pol.step(state)
        steps.append(ctx.chunk_step)
        chunks.append(ctx.chunk)
    assert steps == [0, 1, 2, 3, 0, 1, 2, 3, 0] and pol.replans == 3
    assert ctx.chunk.shape == (CHUNK_HORIZON, 7) and ctx.samples.shape == (4, CHUNK_HORIZON, 7)
    assert np.all(np.isfinite(ctx.samples))
    assert not np.allclose(ctx.samples[0], ctx.samples[1]), "z samples must differ"
    assert chunks[1] is chunks[0], "between re-plans the chunk is played, not re-predicted"
    none = ACTPolicy(ck, encoder, n_samples=0)
    none.reset(state)
    none.observe(images)
    assert none.step(state).samples is None


def test_samples_are_mc_dropout_draws_that_repeat_and_leave_the_chunk_alone(
    tiny_ckpt, tiny_data, encoder
):
    """The alternative chunks decode ``z ~ N(0, I)`` with the decoder's dropout on (the prior
    alone collapsed); the chunk itself (z = 0, dropout off) is the same either way, the draws
    repeat for a seed, and the global torch RNG is left untouched."""
    ck, _ = tiny_ckpt
    images, state = _images(tiny_data)

    def first(**kw):
        pol = ACTPolicy(ck, encoder, n_samples=6, seed=3, **kw)
        pol.reset(state)
        pol.observe(images)
        return pol.step(state)

    rng = torch.get_rng_state()
    a, b, prior = first(), first(), first(sample_dropout=False)
    assert torch.equal(rng, torch.get_rng_state())
    assert np.array_equal(a.samples, b.samples), "same seed, same draws"
    assert np.allclose(a.chunk, prior.chunk, atol=1e-5), "the chunk is the z = 0 plan"
    assert not np.allclose(a.samples, prior.samples, atol=1e-4), "dropout is on for samples"
    assert not ck.model.training, "the model is back in eval mode"


def test_pause_and_resume_mid_chunk_without_reset(tiny_ckpt, tiny_data, encoder):
    ck, _ = tiny_ckpt
    pol = ACTPolicy(ck, encoder, replan_every=10, n_samples=2)
    images, state = _images(tiny_data, 0)
    pol.reset(state)
    for _ in range(4):
        pol.observe(images)
        ctx = pol.step(state)
    assert ctx.chunk_step == 3
    pol.pause()
    for _ in range(5):  # the executor keeps stepping a held policy: nothing advances
        held = pol.step(state)
        assert held.paused and held.chunk_step == 3 and held.chunk is ctx.chunk
    assert pol.context().paused and pol.replans == 1
    later, state2 = _images(tiny_data, 30)
    pol.resume(state2)
    pol.observe(later)
    after = pol.step(state2)
    assert not after.paused and after.chunk_step == 0 and pol.replans == 2
    assert not np.allclose(after.chunk, ctx.chunk), "resumed: re-planned from the new state"
    pol.observe(later)
    assert pol.step(state2).chunk_step == 1


def test_temporal_ensembling_averages_the_plans_that_reach_each_tick(tiny_ckpt, tiny_data, encoder):
    ck, _ = tiny_ckpt
    m = 0.5
    ens = ACTPolicy(ck, encoder, replan_every=4, n_samples=0, ensemble=m)
    raw = ACTPolicy(ck, encoder, replan_every=4, n_samples=0)
    frames = [_images(tiny_data, k) for k in (0, 20, 40)]
    plans, played = [], []
    for pol, out in ((raw, plans), (ens, played)):
        pol.reset(frames[0][1])
        for images, state in frames:
            for _ in range(4):  # one re-plan, then three ticks playing it
                pol.observe(images)
                ctx = pol.step(state)
                if ctx.chunk_step == 0:
                    out.append(ctx.chunk)
    c1, c2, c3 = plans
    np.testing.assert_allclose(played[0], c1)  # nothing to average with yet
    w1, w2, w3 = 1.0, np.exp(-m), np.exp(-2 * m)  # the oldest plan weighs most (ACT)
    np.testing.assert_allclose(played[1][:96], (w1 * c1[4:] + w2 * c2[:96]) / (w1 + w2))
    np.testing.assert_allclose(played[1][96:], c2[96:])  # only the new plan reaches these
    both = (w1 * c1[8:] + w2 * c2[4:96] + w3 * c3[:92]) / (w1 + w2 + w3)
    np.testing.assert_allclose(played[2][:92], both, rtol=1e-6)
    assert not np.allclose(played[2], c3), "the ensembled chunk is not the newest plan"
    # a resumed policy starts a fresh history: the scene may have changed during the hold
    ens.pause()
    ens.resume(frames[2][1])
    ens.observe(frames[2][0])
    np.testing.assert_allclose(ens.step(frames[2][1]).chunk, c3, rtol=1e-6)
    with pytest.raises(PolicyError, match="ensemble"):
        ACTPolicy(ck, encoder, ensemble=-1.0)


def test_bad_input_is_a_policy_error_and_nothing_advances(tiny_ckpt, tiny_data, encoder):
    ck, _ = tiny_ckpt
    pol = ACTPolicy(ck, encoder)
    images, state = _images(tiny_data)
    with pytest.raises(PolicyError, match="before reset"):
        pol.step(state)
    pol.reset(state)
    with pytest.raises(PolicyError, match="no context yet"):
        pol.context()
    with pytest.raises(PolicyError, match="no 'top' image"):
        pol.step(state)
    pol.observe({"top": images["top"], "wrist": None})
    with pytest.raises(PolicyError, match="no 'wrist' image"):
        pol.step(state)
    pol.observe(images)
    good = pol.step(state)
    nan = _state(np.where(np.arange(7) == 2, np.nan, state.q))
    pol._since_replan = pol.replan_every  # a re-plan is due on this tick
    with pytest.raises(PolicyError, match="not finite"):
        pol.step(nan)
    assert pol.context() is good, "a refused re-plan keeps the previous context"


def test_the_policy_refuses_another_encoder(tiny_ckpt, encoder):
    from monitor.encoders import make_encoder

    ck, _ = tiny_ckpt
    with pytest.raises(CheckpointError, match="trained on encoder"):
        ACTPolicy(ck, make_encoder("effnet-shallow"))
    with pytest.raises(CheckpointError, match="pooled"):
        ACTPolicy(ck, FeatureCache(encoder, 4))
