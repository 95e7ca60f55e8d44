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
    ace_cell_size,
    clean_threshold,
    obs_embedding,
    window_sum,
)
from monitor.features import N_ENDS, EpisodeFeatures
from monitor.training import CacheEntry

T = 40


def _episode(
    seed: int, *, shift: float = 0.0, at: int | None = None, invalid=(), n_ticks: int = T
) -> EpisodeFeatures:
    """A synthetic episode of ``n_ticks``: smooth latents; from tick ``at`` on, ``shift`` is
    added to the top latent and to the chunk (an observation and an action anomaly)."""
    T = n_ticks
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(1, 128, 16, 16)).astype(np.float32)
    zt = np.repeat(base, T, axis=0) + 0.05 * rng.normal(size=(T, 128, 16, 16)).astype(np.float32)
    zw = np.repeat(zt[:, None], 2, axis=1)
    chunk = np.repeat(
        np.linspace(0, 1, 100, dtype=np.float32)[None, None, :, None], T, axis=0
    ) * np.ones((T, 2, 100, 7), np.float32)
    chunk = chunk + 0.01 * rng.normal(size=chunk.shape).astype(np.float32)
    # the TCP endpoints travel 0.3 m over the episode and the samples agree to ~1 mm (well
    # inside FIPER's cell, 3 % of that range): clean ACE is 0; the shift spreads them
    path = np.linspace(0.1, 0.4, T, dtype=np.float32)[:, None, None, None]
    ends = path + 0.001 * rng.normal(size=(T, 2, N_ENDS, 3)).astype(np.float32)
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
        # three clean rollouts bound α ≥ 0.25 only (rank ⌈4·0.75⌉ = 3: their largest maximum)
        lambda: FIPERStyle(window=5, cfg=RNDConfig(epochs=3), alpha=0.25),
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
    # an episode shorter than the window: the sums of what there is
    np.testing.assert_allclose(window_sum(x[:2], 15)[:, 0], [0, 1])


def test_ace_counts_distinct_cells_in_bits():
    ep = _episode(1)
    ends = np.zeros((T, 2, 5, 3), np.float32)  # the chunk and four samples
    ends[0, 0] = [[0.001, 0, 0]] * 5  # one cell → entropy 0
    ends[0, 1] = [[0.05 * k, 0, 0] for k in range(5)]  # five cells → log2 5
    ends[1, 0, 2:] = np.nan  # two valid points in two cells → 1 bit
    ends[1, 0, 0], ends[1, 0, 1] = [0, 0, 0], [0.1, 0, 0]
    ends[2, 0] = np.nan
    ends[3, 0] = [[0.5 + 0.003 * k, 0.2, 0.1] for k in range(5)]  # agree within a cell
    ends[3, 1] = [[0.0, 0, 0]] * 3 + [[0.05, 0, 0]] * 2  # counts 3 and 2
    ep.ends = ends
    a = ace(ep, 0.02)
    assert a[0, 0] == 0.0
    assert a[0, 1] == pytest.approx(math.log2(5))
    assert a[1, 0] == pytest.approx(1.0)
    assert math.isnan(a[2, 0])
    assert a[3, 0] == 0.0  # the grid is anchored at the samples: agreeing samples collapse
    assert a[3, 1] == pytest.approx(-(0.6 * math.log2(0.6) + 0.4 * math.log2(0.4)))
    # the same spread anywhere in the workspace gives the same ACE (per-tick origin)
    moved = ep.ends.copy()
    moved[3, 1] += np.float32(0.0137)
    ep.ends = moved
    assert ace(ep, 0.02)[3, 1] == a[3, 1]
    with pytest.raises(Exception, match="positive"):
        ace(ep, 0.0)


def test_ace_cell_is_fipers_three_percent_of_each_arms_clean_range():
    eps = [_episode(s) for s in (1, 2)]
    e = eps[0].ends.copy()
    e[:, 1, :, 0] += 0.5  # the right arm works 0.5 m further along x
    eps[0].ends = e
    cell = ace_cell_size(eps)
    for i in range(2):
        pts = np.concatenate([x.ends[:, i].reshape(-1, 3) for x in eps]).astype(np.float64)
        np.testing.assert_allclose(cell[i], 0.03 * (pts.max(0) - pts.min(0)))
    assert cell[1, 0] > 2 * cell[0, 0]
    # an axis with no range takes the arm's largest range
    flat = _episode(3)
    e = flat.ends.copy()
    e[..., 2] = 0.25
    flat.ends = e
    cell = ace_cell_size([flat])
    assert (cell[:, 2] == cell.max(axis=1)).all() and (cell > 0).all()
    held = _episode(4)  # the right arm held at home (no samples): it borrows the left's cell
    e = held.ends.copy()
    e[:, 1] = np.nan
    e[:, 1, 0] = [0.2, 0.1, 0.3]
    held.ends = e
    cell = ace_cell_size([held])
    assert (cell[1] == cell[0]).all()
    held.ends = np.full_like(held.ends, np.nan)
    with pytest.raises(Exception, match="n_samples"):
        ace_cell_size([held])


def test_obs_embedding_shape():
    e = obs_embedding(_episode(2))
    assert e.shape == (T, 2, 128 * 16 + 128 * 4)


@pytest.mark.parametrize(
    "make",
    [
        lambda: PCAKMeans(n_components=4, k=3),
        lambda: RNDA(RNDConfig(epochs=2)),
        lambda: FIPERStyle(window=5, cfg=RNDConfig(epochs=2), alpha=0.25),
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
    m.wrist_size = 128  # fitted on 128² wrist views: its live extractor must encode them so
    m.save(path)
    back = load_monitor(path)
    assert type(back) is type(m) and back.frozen and back.wrist_size == 128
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


# --------------------------------------------------------------------------- FIPER, made faithful


def test_conformal_threshold_takes_the_n_plus_one_rank_of_the_clean_maxima():
    from monitor.baselines import conformal_rank, conformal_threshold

    m = [5.0, 1.0, 4.0, 2.0, 3.0, float("nan")]  # n = 5 finite
    assert conformal_rank(5, 0.2) == 5  # ⌈6 · 0.8⌉ = ⌈4.8⌉
    assert conformal_threshold(m, 0.2) == 5.0
    assert conformal_threshold(m, 0.5) == 3.0  # ⌈6 · 0.5⌉ = 3rd smallest
    assert conformal_threshold(m, 0.05) == math.inf  # ⌈5.7⌉ = 6 > 5: cannot bound α
    ranks = np.arange(1.0, 40.0)  # 1 … 39
    assert conformal_rank(19, 0.05) == 19 and conformal_threshold(ranks[:19], 0.05) == 19.0
    assert conformal_threshold(ranks, 0.05) == 38.0  # ⌈40 · 0.95⌉ = 38, not the plain quantile
    assert np.quantile(ranks, 0.95) != 38.0
    with pytest.raises(Exception, match="D_clean"):
        conformal_threshold([float("nan")])
    with pytest.raises(Exception, match="alpha"):
        conformal_rank(10, 1.5)


def _constant_spread(ep: EpisodeFeatures) -> EpisodeFeatures:
    """Endpoints that always spread into five cells: ACE is log2 5 at every tick."""
    n = ep.n_ticks
    path = np.linspace(0.1, 0.4, n)[:, None, None, None]
    fan = np.zeros((1, 1, N_ENDS, 3))
    fan[..., 0] = 0.05 * np.arange(N_ENDS)
    ep.ends = (path + fan).astype(np.float32) * np.ones((n, 2, N_ENDS, 3), np.float32)
    return ep


def test_a_constant_ace_never_crosses_its_own_threshold():
    """A constant ACE (here ln 5) never crosses the threshold set from it: its window sums
    are one exact value (integer micro-bits, summed exactly; differences of a running float
    sum land ±2e-13 around it), however long the episode — while the observation leg is
    above its own threshold all along."""
    full = window_sum(np.full((400, 2), math.log(5)), 15)[14:]
    assert (full == full[0]).all()  # a running-difference float form drifts by ulps here

    clean = [_constant_spread(_episode(s)) for s in range(10, 13)]
    train = [_episode(s) for s in range(4)]
    m = FIPERStyle(window=5, cfg=RNDConfig(epochs=3), alpha=0.25)
    m.fit_features(train, clean)
    m.freeze()
    for n in (40, 333):
        ep = _constant_spread(_episode(77, shift=3.0, at=0, n_ticks=n))
        o, a = m._raw(ep)
        for i, arm in enumerate(("left", "right")):
            assert (a[4:, i] == m.tau_ace[arm]).all()  # exact: the clean maximum itself
            assert (o[4:, i] > m.tau_obs[arm]).mean() > 0.9  # the other leg would alarm
        res = m.run_features(ep)
        assert not any(res[arm][0].any() for arm in ("left", "right"))
        assert np.nanmax(m.scores(ep)) == pytest.approx(1.0)


def test_fiper_thresholds_are_conformal_on_d_clean_and_equality_does_not_alarm(data):
    from monitor.baselines import conformal_threshold

    train, clean = data
    m = _fitted(FIPERStyle, data, window=5, cfg=RNDConfig(epochs=2), alpha=0.25)
    raw = [m._raw(e) for e in clean]
    for i, arm in enumerate(("left", "right")):
        mo = [float(o[:, i].max()) for o, _ in raw]
        assert m.tau_obs[arm] == conformal_threshold(mo, 0.25) == max(mo)
        # the clean rollout that attains τ_obs does not alarm there (strict inequality)
        best = clean[int(np.argmax(mo))]
        o, _ = m._raw(best)
        assert np.isclose(o[:, i].max(), m.tau_obs[arm])
        assert (m.scores(best)[:, i] <= 1.0).all()
    assert m.operating_point()["alpha"] == 0.25


def test_too_few_clean_rollouts_for_alpha_give_infinite_thresholds_and_say_so(data, caplog):
    train, clean = data
    m = FIPERStyle(window=5, cfg=RNDConfig(epochs=2))  # α = 0.05 needs ≥ 19 clean rollouts
    with caplog.at_level("WARNING", logger="monitor.baselines"):
        info = m.fit_features(train, clean)
    assert info["left"]["rank"] == 4 > info["left"]["n_clean"] == 3
    assert m.tau_obs["left"] == math.inf and m.tau_ace["left"] == math.inf
    assert "Record at least 19" in caplog.text
    m.freeze()
    ep = _episode(99, shift=3.0, at=10)
    y, s = m.run_features(ep)["left"]
    assert not y.any() and (s == 0).all()


def test_an_old_fiper_checkpoint_is_refused_with_the_fix(data, tmp_path):
    from monitor.base import load_monitor, read_blob, save_blob
    from patchmon.errors import CheckpointError

    m = _fitted(FIPERStyle, data, window=5, cfg=RNDConfig(epochs=1), alpha=0.25)
    path = tmp_path / "fiper.pt"
    m.save(path)
    assert load_monitor(path).operating_point() == m.operating_point()
    blob = read_blob(path)
    del blob["version"]  # a checkpoint written before the fix
    save_blob(blob, path)
    with pytest.raises(CheckpointError, match="re-fit it: delete"):
        load_monitor(path)
    # the other baselines' checkpoints (version 1, no key) still load
    pk = _fitted(PCAKMeans, data, n_components=4, k=3)
    pk.save(tmp_path / "pk.pt")
    blob = read_blob(tmp_path / "pk.pt")
    del blob["version"]
    save_blob(blob, tmp_path / "pk.pt")
    assert load_monitor(tmp_path / "pk.pt").threshold == pk.threshold


def test_fiper_reads_the_policys_own_embedding_when_the_features_carry_one(data, tmp_path):
    """The hook for a learned policy: features with ``policy_emb`` (T, 2, D) train the
    observation RND on it; the scripted cell's features have none (the shared embedding)."""
    from monitor.base import load_monitor

    def with_emb(ep, seed, shift=0.0):
        rng = np.random.default_rng(seed)
        emb = rng.normal(size=(ep.n_ticks, 2, 24)).astype(np.float32)
        emb[25:] += shift
        ep.policy_emb = emb
        return ep

    train = [with_emb(_episode(s), s) for s in range(4)]
    clean = [with_emb(_episode(s), s) for s in range(10, 13)]
    m = FIPERStyle(window=5, cfg=RNDConfig(epochs=3), alpha=0.25)
    info = m.fit_features(train, clean)
    assert info["obs_source"] == "policy" and m.c_in == 24
    m.freeze()
    ep = with_emb(_episode(99, shift=3.0, at=25), 99, shift=4.0)
    y, _ = m.run_features(ep)["left"]
    assert y[30:].all() and not y[:5].any()
    m.save(tmp_path / "f.pt")
    back = load_monitor(tmp_path / "f.pt")
    np.testing.assert_allclose(back.scores(ep), m.scores(ep), rtol=1e-6)
    with pytest.raises(Exception, match="policy_emb"):
        m.scores(_episode(5))  # no embedding: a clear error, not the wrong input
    mixed = FIPERStyle(window=5, cfg=RNDConfig(epochs=1), alpha=0.25)
    with pytest.raises(Exception, match="same policy"):
        mixed.fit_features(train, data[1])
    plain = _fitted(FIPERStyle, data, window=5, cfg=RNDConfig(epochs=1), alpha=0.25)
    assert plain.obs_source == "encoder" and plain.c_in == 2560
