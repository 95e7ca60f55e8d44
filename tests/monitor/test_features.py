"""Shared per-tick features: one backbone pass for both encoders, the on-disk store (real MCAP
recording, real encoder, real geometry), and PATCH from features = PATCH from frames."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from drivers.sim.dataset import record_episode
from drivers.sim.episode import EpisodeConfig
from monitor import DEFAULT_CHECKPOINT
from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.encoders import encode_shared, make_encoder, make_monitor_encoder
from monitor.features import FeatureExtractor, FeatureStore, GeometrySettings
from monitor.geometry import corridor
from monitor.patch import Calibration, PatchConfig, PatchMonitor
from patchmon.contracts import ARMS
from patchmon.recording import RecordingReader


@pytest.fixture(scope="module")
def encoders():
    # as a store builds them: the wrist views at the wrist_size setting
    return {n: make_monitor_encoder(n) for n in ("effnet", "effnet-shallow")}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("feat") / "c2.mcap"
    record_episode(EpisodeConfig(scenario="C2", seed=5, seconds=1.6), path)
    return path


def test_shared_pass_equals_separate_encoders(encoders):
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (3, 120, 160, 3), dtype=np.uint8)
    shared = encode_shared(list(encoders.values()), imgs)
    for enc, z in zip(encoders.values(), shared, strict=True):
        np.testing.assert_allclose(z, enc.encode(imgs), atol=1e-5)
    # the two cuts are different features
    assert not np.allclose(shared[0], shared[1], atol=0.1)


def test_store_round_trip_and_latent_cache_hits(cell, recording, encoders, tmp_path):
    store = FeatureStore(tmp_path / "cache", cell, list(encoders), stride=2)
    assert not store.cached(recording)
    ep = store.get(recording)
    assert store.cached(recording) and store.computed == 1
    n_frames = RecordingReader(recording).n_frames
    assert ep.n_ticks == -(-n_frames // 2)
    assert ep.valid.all()
    # tick 3 = recorded frame 6: latents and corridor match a direct computation
    rf = list(RecordingReader(recording).frames())[6]
    f = rf.frame
    z = encoders["effnet"].encode([f.top])[0]
    np.testing.assert_allclose(np.asarray(ep.latents["effnet"].z_top[3], np.float32), z, atol=2e-2)
    ext = FeatureExtractor(cell, encoders)
    P = corridor(
        ext.kins["left"],
        ext.top,
        f.arms["left"].q,
        f.policy["left"].remaining,
        tolerance_m=cell.corridor_tolerance,
        grid=ext.grid,
        roi=ext.roi,
        stride=2,
        blend_steps=5,
    )
    np.testing.assert_allclose(np.asarray(ep.P[3, 0], np.float32), P, atol=1e-3)
    assert np.isfinite(ep.ends[3][:, :5]).all()  # the chunk and its four samples have endpoints
    assert np.isnan(ep.ends[3][:, 5:]).all()  # and no more (the scripted policy samples 4)
    truth = ep.truth("left")
    assert all(t.event_class == "C2" for t in truth)
    # a second store on the same folder loads without encoding anything
    again = FeatureStore(tmp_path / "cache", cell, list(encoders), stride=2)
    ep2 = again.get(recording)
    assert again.computed == 0
    assert all(c.frames_encoded == 0 for c in again.caches.values())
    np.testing.assert_array_equal(ep2.S, ep.S)


def test_patch_from_features_matches_patch_from_frames(cell, recording, encoders, tmp_path):
    torch.manual_seed(0)
    models = {a: LatentDynamics(DynamicsConfig.light(hidden=32, n_res=1)) for a in ARMS}
    cal = {a: Calibration(1.0, 0.3) for a in ARMS}
    mon = PatchMonitor(cell, PatchConfig(), encoders["effnet"], models, cal)
    live = []
    for k, rf in enumerate(RecordingReader(recording).frames()):
        if k % 2 == 0:
            s = mon.step(rf.frame)
            live.append([(s[a].y, s[a].rho) for a in ARMS])
    ep = FeatureStore(tmp_path / "c", cell, list(encoders), stride=2).get(recording)
    mon.reset()
    from_feat = []
    for k in range(ep.n_ticks):
        s = mon.step_features(ep.tick(k, ["effnet"]))
        assert not s["left"].failsafe
        from_feat.append([(s[a].y, s[a].rho) for a in ARMS])
    live_rho = np.array([[r for _, r in t] for t in live])
    feat_rho = np.array([[r for _, r in t] for t in from_feat])
    # the stored latents are float16 (as the training cache): equal up to that rounding
    np.testing.assert_allclose(feat_rho, live_rho, atol=0.02)
    assert feat_rho.max() > 0  # the comparison is not between two all-zero traces


def test_the_live_step_decides_from_the_extractors_features(cell, recording):
    """PATCH's frame path is the feature extractor's: ``step(frame)`` equals
    ``step_features`` of an independent :class:`FeatureExtractor`'s features of the same
    frame, bit for bit, tick after tick (the shipped checkpoint, its wrists at 128²; the right
    arm's policy held for a stretch, so a held arm's maps and re-settling are on the path)."""
    live = PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT, cell)
    feat = PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT, cell)
    for mon in (live, feat):  # a low η, so that evidence, the EMA and the latch have work
        for arm in ARMS:
            mon.set_calibration(arm, 0.2, 0.5)
    ext = FeatureExtractor(cell, {"effnet": feat.encoder}, GeometrySettings.of(feat.config))
    maps = ("e", "X", "S", "P", "R_bar", "region")
    held = 0
    for k, rf in enumerate(RecordingReader(recording).frames(every=2)):
        f = rf.frame
        if 8 <= k < 16:  # the right arm held: its S_t is its body only
            f = replace(f, policy={**f.policy, "right": replace(f.policy["right"], paused=True)})
            held += 1
        tf = ext.extract(f)
        a, b = live.step(f), feat.step_features(tf)
        for arm in ARMS:
            assert not a[arm].failsafe and not b[arm].failsafe
            for m in maps:
                np.testing.assert_array_equal(getattr(a[arm], m), getattr(b[arm], m), err_msg=m)
            assert (a[arm].y, a[arm].rho, a[arm].latch) == (b[arm].y, b[arm].rho, b[arm].latch)
        # and the features are the monitor's own: its encoder, its maps
        np.testing.assert_array_equal(tf.z_top["effnet"], live.encoder.encode([f.top])[0])
        np.testing.assert_array_equal(a["left"].P, tf.P[0])
    assert held == 8 and max(s.rho for s in a.values()) > 0


def test_invalid_tick_holds(cell, recording, encoders):
    mon = PatchMonitor(
        cell,
        PatchConfig(),
        encoders["effnet"],
        {a: LatentDynamics(DynamicsConfig.light(hidden=32, n_res=1)) for a in ARMS},
        {a: Calibration(1.0, 0.3) for a in ARMS},
    )
    f = next(iter(RecordingReader(recording).frames())).frame
    ext = FeatureExtractor(cell, encoders)
    tf = ext.extract(replace(f, top=None))
    assert not tf.valid and "top" in tf.reason
    sig = mon.step_features(tf)
    assert all(sig[a].y and sig[a].failsafe for a in ARMS)
    ok = ext.extract(f)
    assert ok.valid
    sig = mon.step_features(ok)
    assert not any(sig[a].failsafe for a in ARMS)


def test_streaming_baseline_matches_the_offline_scores(cell, recording, encoders, tmp_path):
    """A baseline live (``step(frame)``: its own feature pass, streaming windows) gives the
    scores the benchmark computes offline for the same ticks (up to the float16 storage of
    cached latents); a bad frame holds."""
    from monitor.baselines import FIPERStyle, PCAKMeans, RNDConfig

    ep = FeatureStore(tmp_path / "c", cell, list(encoders), stride=2).get(recording)
    frames = [rf.frame for rf in RecordingReader(recording).frames(every=2)]
    # alpha 0.5: with one clean episode the default alpha's conformal thresholds are +inf and
    # every FIPER-style score would be 0, which would compare nothing
    fiper = FIPERStyle(window=4, cfg=RNDConfig(epochs=2), alpha=0.5)
    for mon in (PCAKMeans(n_components=4, k=2), fiper):
        mon.fit_features([ep], [ep], cell)
        mon.freeze()
        offline = mon.run_features(ep)
        mon.reset()
        sigs = [mon.step(f) for f in frames]
        got = np.array([[sig[a].score for a in ARMS] for sig in sigs])
        want = np.stack([offline[a][1] for a in ARMS], axis=1)
        np.testing.assert_allclose(got, want, rtol=0.05, atol=1e-3)
        assert [s["left"].seq for s in sigs] == [f.seq for f in frames]
        sig = mon.step(replace(frames[0], top=None))
        assert all(sig[a].y and sig[a].failsafe for a in ARMS)


def test_wrist_views_at_128_cache_apart_and_stream_as_stored(cell, recording, encoders, tmp_path):
    """A store at ``wrist_size=128`` keeps its latents beside those at 256 (another spec, another
    cache key: the top latents agree, the wrist latents do not), and PATCH streaming frames with
    a 128-wrist encoder scores what it scores from that store's features."""
    big = FeatureStore(tmp_path / "c", cell, ["effnet"], stride=2, wrist_size=256).get(recording)
    store = FeatureStore(tmp_path / "c", cell, ["effnet"], stride=2, wrist_size=128)
    assert not store.cached(recording)
    ep = store.get(recording)
    assert store.computed == 1
    a, b = big.latents["effnet"], ep.latents["effnet"]
    np.testing.assert_array_equal(np.asarray(a.z_top), np.asarray(b.z_top))
    zw = np.asarray(b.z_wrist, np.float32)
    assert not np.allclose(np.asarray(a.z_wrist, np.float32), zw, atol=0.1)
    np.testing.assert_array_equal(zw[..., 0::2, 0::2], zw[..., 1::2, 1::2])

    torch.manual_seed(0)
    models = {a: LatentDynamics(DynamicsConfig.light(hidden=32, n_res=1)) for a in ARMS}
    cal = {a: Calibration(1.0, 0.3) for a in ARMS}
    enc = make_encoder("effnet", wrist_size=128)
    mon = PatchMonitor(cell, PatchConfig(), enc, models, cal)
    live = []
    for k, rf in enumerate(RecordingReader(recording).frames()):
        if k % 2 == 0:
            s = mon.step(rf.frame)
            live.append([s[a].rho for a in ARMS])
    mon.reset()
    feat = [
        [s.rho for s in mon.step_features(ep.tick(k, ["effnet"])).values()]
        for k in range(ep.n_ticks)
    ]
    np.testing.assert_allclose(np.array(feat), np.array(live), atol=0.02)
    assert np.array(feat).max() > 0


def test_stacked_float16_equals_stack_then_cast():
    from monitor.features import _stack_f16

    rng = np.random.default_rng(1)
    arrays = [(rng.standard_normal((3, 4, 4)) * 300).astype(np.float32) for _ in range(5)]
    arrays[2][0, 0, 0] = np.nan
    arrays[3][1, 1, 1] = -0.0
    want = np.stack(arrays).astype(np.float16)
    got = _stack_f16(arrays)
    assert got.dtype == np.float16 and got.shape == want.shape
    assert np.array_equal(got.view(np.uint16), want.view(np.uint16))
