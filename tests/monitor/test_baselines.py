"""The scalar baselines on hand-built feature episodes: causality, operating points from D_clean,
fail-safe on invalid ticks, ACE and the windowed sums."""

from __future__ import annotations

import math

import numpy as np
import pytest

from monitor.baselines import (
    RNDA,
    FIPERStyle,
    FrozenError,
    PCAKMeans,
    RNDConfig,
    ace,
    clean_threshold,
    obs_embedding,
    window_sum,
)
from monitor.features import N_ENDS, EpisodeFeatures
from monitor.training import CacheEntry

T = 40


def _episode(
    seed: int, *, shift: float = 0.0, at: int | None = None, invalid=()
) -> EpisodeFeatures:
    """A synthetic episode: smooth latents; from tick ``at`` on, ``shift`` is added to the top
    latent and to the chunk (an observation and an action anomaly)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(1, 128, 16, 16)).astype(np.float32)
    zt = np.repeat(base, T, axis=0) + 0.05 * rng.normal(size=(T, 128, 16, 16)).astype(np.float32)
    zw = np.repeat(zt[:, None], 2, axis=1)
    chunk = np.repeat(
        np.linspace(0, 1, 100, dtype=np.float32)[None, None, :, None], T, axis=0
    ) * np.ones((T, 2, 100, 7), np.float32)
    chunk = chunk + 0.01 * rng.normal(size=chunk.shape).astype(np.float32)
    ends = 0.3 + 0.006 * rng.normal(size=(T, 2, N_ENDS, 3)).astype(np.float32)
    if at is not None:
        zt[at:] += shift
        zw[at:] += shift
        chunk[at:] += shift
        ends[at:] += 0.05 * shift * rng.normal(size=ends[at:].shape).astype(np.float32)
    valid = np.ones(T, bool)
    valid[list(invalid)] = False
    q = np.zeros((T, 2, 7), np.float32)
    entry = CacheEntry(
        source=f"ep{seed}",
        z_top=zt.astype(np.float16),
        z_wrist=zw.astype(np.float16),
        q=q,
        tau=q.copy(),
        action=q.copy(),
        chunk_step=np.tile(np.arange(T, dtype=np.int32)[:, None] % 10, (1, 2)),
        policy_id=np.full((T, 2), "p", dtype=np.str_),
        seq=np.arange(T, dtype=np.int64) * 2,
        t=np.arange(T) / 15.0,
        valid=valid,
    )
    zeros = np.zeros((T, 2, 16, 16), np.float16)
    return EpisodeFeatures(
        source=f"ep{seed}",
        latents={"effnet": entry},
        S=zeros,
        P=zeros,
        effort=np.zeros((T, 2), np.float32),
        chunk=chunk.astype(np.float16),
        ends=ends,
        gt_class=np.full((T, 2), "", dtype="<U4"),
        gt_present=np.zeros((T, 2), bool),
        gt_in_corridor=np.zeros((T, 2), bool),
    )


def _prefix(ep: EpisodeFeatures, n: int) -> EpisodeFeatures:
    b = ep.base
    entry = CacheEntry(
        source=b.source,
        **{
            k: getattr(b, k)[:n]
            for k in ("z_top", "z_wrist", "q", "tau", "action", "chunk_step", "policy_id", "seq")
        },
        t=b.t[:n],
        valid=b.valid[:n],
    )
    kw = {k: getattr(ep, k)[:n] for k in ("S", "P", "effort", "chunk", "ends", "gt_class")}
    return EpisodeFeatures(
        source=ep.source,
        latents={"effnet": entry},
        gt_present=ep.gt_present[:n],
        gt_in_corridor=ep.gt_in_corridor[:n],
        **kw,
    )


@pytest.fixture(scope="module")
def data():
    train = [_episode(s) for s in range(4)]
    clean = [_episode(s) for s in range(10, 13)]
    return train, clean


def _fitted(cls, data, **kw):
    m = cls(**kw)
    m.fit_features(*data)
    m.freeze()
    return m


@pytest.mark.parametrize(
    "make",
    [
        lambda: PCAKMeans(n_components=4, k=3),
        lambda: RNDA(RNDConfig(epochs=3)),
        lambda: FIPERStyle(window=5, cfg=RNDConfig(epochs=3)),
    ],
    ids=["pca-kmeans", "rnd-a", "fiper"],
)
def test_baseline_is_causal_flags_anomaly_and_holds_on_invalid(make, data):
    m = make()
    info = m.fit_features(*data)
    assert info
    m.freeze()
    ep = _episode(99, shift=3.0, at=25, invalid=(5,))
    s = m.scores(ep)
    # causal: scoring a prefix gives the prefix of the scores
    for n in (12, 26, 33):
        np.testing.assert_allclose(m.scores(_prefix(ep, n)), s[:n], rtol=1e-5, atol=1e-6)
    res = m.run_features(ep)
    for arm in ("left", "right"):
        y, sc = res[arm]
        assert y.shape == (T,) and sc.shape == (T,)
        assert y[5] and math.isnan(sc[5])  # cannot decide → hold
        assert y[30:].all()  # a large shift in both observation and actions alarms
        assert not y[:5].any()  # the clean start stays quiet
    # frozen: cannot be re-fitted
    with pytest.raises(FrozenError):
        m.fit_features(*data)


def test_operating_point_comes_from_clean_maxima(data):
    m = _fitted(PCAKMeans, data, n_components=4, k=3)
    train, clean = data
    maxima = [np.nanmax(m.scores(e)[:, i]) for e in clean for i in range(2)]
    assert m.threshold == pytest.approx(np.quantile(maxima, 0.95))
    op = m.operating_point()
    assert op["threshold"] == m.threshold


def test_clean_threshold_and_window_sum():
    assert clean_threshold([1.0, 2.0, 3.0, float("nan")], 0.5) == 2.0
    with pytest.raises(Exception, match="D_clean"):
        clean_threshold([])
    x = np.arange(6, dtype=float)[:, None]
    np.testing.assert_allclose(window_sum(x, 3)[:, 0], [0, 1, 3, 6, 9, 12])


def test_ace_counts_distinct_cells():
    ep = _episode(1)
    ends = np.zeros((T, 2, N_ENDS, 3), np.float32)
    ends[0, 0] = [[0.001, 0, 0]] * 5  # one cell → entropy 0
    ends[0, 1] = [[0.05 * k, 0, 0] for k in range(5)]  # five cells → log 5
    ends[1, 0, 2:] = np.nan  # two valid points in two cells → log 2
    ends[1, 0, 0], ends[1, 0, 1] = [0, 0, 0], [0.1, 0, 0]
    ends[2, 0] = np.nan
    ep.ends = ends
    a = ace(ep, 0.02)
    assert a[0, 0] == pytest.approx(0.0)
    assert a[0, 1] == pytest.approx(math.log(5))
    assert a[1, 0] == pytest.approx(math.log(2))
    assert math.isnan(a[2, 0])


def test_obs_embedding_shape():
    e = obs_embedding(_episode(2))
    assert e.shape == (T, 2, 128 * 16 + 128 * 4)


@pytest.mark.parametrize(
    "make",
    [
        lambda: PCAKMeans(n_components=4, k=3),
        lambda: RNDA(RNDConfig(epochs=2)),
        lambda: FIPERStyle(window=5, cfg=RNDConfig(epochs=2)),
    ],
    ids=["pca-kmeans", "rnd-a", "fiper"],
)
def test_stepping_equals_the_batch_fast_path_and_survives_save_load(make, data, tmp_path):
    """``step_features`` tick by tick (streaming state: FIPER's running window sums) gives the
    decisions and scores of ``run_features``; a saved and re-loaded monitor gives them too."""
    from monitor.base import load_monitor

    m = _fitted(lambda: make(), data)
    ep = _episode(98, shift=2.0, at=20, invalid=(7,))
    batch = m.run_features(ep)
    m.reset()
    steps = [m.step_features(ep.tick(k, ["effnet"])) for k in range(T)]
    for arm in ("left", "right"):
        y, sc = batch[arm]
        assert [s[arm].y for s in steps] == list(y)
        np.testing.assert_allclose([s[arm].score for s in steps], sc, rtol=1e-5, atol=1e-7)
        assert steps[7][arm].failsafe and "holding" in steps[7][arm].reason
        assert not steps[3][arm].failsafe and steps[3][arm].monitor == m.name
        assert steps[3][arm].seq == int(ep.base.seq[3])
    # a second episode after reset starts from empty windows
    m.reset()
    again = [m.step_features(ep.tick(k, ["effnet"]))["left"].score for k in range(T)]
    np.testing.assert_allclose(again, batch["left"][1], rtol=1e-5, atol=1e-7)
    path = tmp_path / f"{m.name}.pt"
    m.save(path)
    back = load_monitor(path)
    assert type(back) is type(m) and back.frozen
    assert back.operating_point() == m.operating_point()
    got = back.run_features(ep)
    np.testing.assert_allclose(got["right"][1], batch["right"][1], rtol=1e-6, atol=1e-7)
    assert (got["right"][0] == batch["right"][0]).all()


def test_running_window_sum_is_the_batch_sum_to_the_bit():
    from monitor.baselines import RunningWindowSum

    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 2))
    x[4, 1] = np.nan
    w = RunningWindowSum(7)
    got = np.stack([w.push(v) for v in x])
    assert np.array_equal(got, window_sum(x, 7))
