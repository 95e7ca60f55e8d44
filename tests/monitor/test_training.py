"""Training F_θ on a tiny real D_train (monitor/training.py): the latent cache, windows,
training that lowers the validation NLL, resume, determinism, the per-arm helpers."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from drivers.sim.dataset import DatasetSizes, build_dataset, episodes, load_manifest  # noqa: E402
from monitor.dynamics import DynamicsConfig  # noqa: E402
from monitor.encoders import make_monitor_encoder  # noqa: E402
from monitor.training import (  # noqa: E402
    LatentCache,
    TrainingConfig,
    TrainingError,
    build_samples,
    load_dynamics,
    residuals,
    train_dynamics,
)
from patchmon.contracts import ARMS  # noqa: E402
from patchmon.recording import RecordingReader  # noqa: E402

torch.set_num_threads(2)

STRIDE = 2  # 15 Hz monitor ticks from the 30 Hz recordings
TINY = TrainingConfig(
    dynamics=DynamicsConfig.light(hidden=32, n_res=1), batch_size=8, lr=3e-3, stride=STRIDE
)
# one torch thread: the tiny model gains nothing from two, and a second thread makes a busy
# 2-core machine (tests running beside other work) many times slower
RUN = {"progress": False, "threads": 1}


def tiny(**changes) -> TrainingConfig:
    return TINY.with_changes(**changes)


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> Path:
    """Three real 1.5 s C1 recordings of the simulated cell in split 'train'."""
    root = tmp_path_factory.mktemp("dtrain")
    sizes = DatasetSizes(
        train=3, clean=0, eval_per_class=0, rack=0, unseen_per_class=0, unseen_rack=0, seconds=1.5
    )
    build_dataset(root, sizes, workers=1)
    return root


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("latent_cache")


@pytest.fixture(scope="session")
def trained(dataset, cache_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt") / "left.pt"
    return train_dynamics(
        dataset, out, arm="left", training=tiny(epochs=4, seed=0), cache_dir=cache_dir, **RUN
    )


def test_validation_nll_falls_and_checkpoint_holds_everything(trained):
    s = trained
    assert s.epochs == 4 and len(s.val_nll) == 4
    assert s.val_nll[-1] < s.val_nll[0]
    assert s.initial_val_nll is not None and s.val_nll[0] < s.initial_val_nll
    assert len(s.train_episodes) == 2 and len(s.val_episodes) == 1  # split by episode
    assert not set(s.train_episodes) & set(s.val_episodes)
    ckpt = torch.load(s.checkpoint, map_location="cpu", weights_only=True)
    for key in (
        "model",
        "optimizer",
        "config",
        "encoder",
        "projection",
        "epoch",
        "history",
        "normalization",
    ):
        assert key in ckpt
    assert ckpt["epoch"] == 4 and ckpt["arm"] == "left" and ckpt["stride"] == STRIDE
    assert ckpt["encoder"]["name"] == "efficientnet-lite0/s16"
    assert ckpt["projection"].shape == (128, 112)
    model, _ = load_dynamics(s.checkpoint, arm="left")
    assert model.config == TINY.dynamics


def test_residuals_for_calibration(trained, dataset, cache_dir):
    s = trained
    assert s.train_residuals.shape == (s.n_train_windows, 16, 16)
    assert s.val_residuals.shape == (s.n_val_windows, 16, 16)
    assert np.isfinite(s.train_residuals).all()
    saved = np.load(s.residuals_path)
    np.testing.assert_array_equal(saved["train"], s.train_residuals)
    np.testing.assert_array_equal(saved["val"], s.val_residuals)
    # residuals() recomputes them from the model and the windows
    model, _ = load_dynamics(s.checkpoint)
    cache = LatentCache(cache_dir, make_monitor_encoder("effnet"), stride=STRIDE, progress=False)
    val = build_samples(cache.entries([dataset / p for p in s.val_episodes]), "left")
    np.testing.assert_allclose(residuals(model, val), s.val_residuals, atol=1e-5)
    assert cache.frames_encoded == 0


def test_the_largest_effort_on_d_train_is_reported(trained, dataset):
    """``effort_max``: the largest ``max_j |τ_j|`` (6 joints) of the arm over the monitor ticks
    of every D_train episode used, recomputed here from the recordings."""
    from monitor.equations import effort_measure

    peak = max(
        effort_measure(rf.frame.arms["left"].tau)
        for p in trained.train_episodes + trained.val_episodes
        for k, rf in enumerate(RecordingReader(dataset / p).frames())
        if k % STRIDE == 0
    )
    assert trained.effort_max == pytest.approx(peak, rel=1e-6)
    assert 0.0 < trained.effort_max < 12.0


def test_cache_is_reused_and_same_seed_gives_same_result(trained, dataset, cache_dir, tmp_path):
    assert trained.frames_encoded > 0  # the first run encoded (3 episodes × 23 ticks)
    again = train_dynamics(
        dataset,
        tmp_path / "again.pt",
        arm="left",
        training=tiny(epochs=4, seed=0),
        cache_dir=cache_dir,
        **RUN,
    )
    assert again.frames_encoded == 0 and again.cache_hits == 3
    assert again.train_nll == trained.train_nll
    assert again.val_nll == trained.val_nll
    a = torch.load(trained.checkpoint, weights_only=True)["model"]
    b = torch.load(again.checkpoint, weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    other = train_dynamics(
        dataset,
        tmp_path / "seed1.pt",
        arm="left",
        training=tiny(epochs=1, seed=1),
        cache_dir=cache_dir,
        **RUN,
    )
    assert other.frames_encoded == 0
    assert other.train_nll[0] != trained.train_nll[0]


def test_resume_continues_from_the_saved_epoch(trained, dataset, cache_dir, tmp_path):
    out = tmp_path / "resumable.pt"
    before = torch.get_num_threads()
    first = train_dynamics(
        dataset, out, arm="left", training=tiny(epochs=2, seed=0), cache_dir=cache_dir, **RUN
    )
    assert torch.get_num_threads() == before  # `threads` holds for the call only
    assert torch.load(out, weights_only=True)["epoch"] == 2
    resumed = train_dynamics(
        dataset,
        out,
        arm="left",
        training=tiny(epochs=4, seed=0),
        cache_dir=cache_dir,
        resume=True,
        **RUN,
    )
    assert resumed.resumed_from_epoch == 2
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3, 4]
    assert resumed.history[:2] == first.history
    # resuming visits the same batches as the uninterrupted run
    np.testing.assert_allclose(resumed.val_nll, trained.val_nll, rtol=1e-5)
    # a finished run resumed again trains nothing more
    done = train_dynamics(
        dataset,
        out,
        arm="left",
        training=tiny(epochs=4, seed=0),
        cache_dir=cache_dir,
        resume=True,
        **RUN,
    )
    assert done.resumed_from_epoch == 4 and len(done.history) == 4
    with pytest.raises(TrainingError, match="cannot resume"):
        train_dynamics(
            dataset,
            out,
            arm="right",
            training=tiny(epochs=5, seed=0),
            cache_dir=cache_dir,
            resume=True,
            **RUN,
        )


def test_cache_entries_hold_the_recorded_streams(dataset, cache_dir):
    manifest = load_manifest(dataset)
    path = dataset / episodes(manifest, "train")[0]["path"]
    cache = LatentCache(cache_dir, make_monitor_encoder("effnet"), stride=STRIDE, progress=False)
    e = cache.get(path)
    assert cache.frames_encoded == 0 and cache.hits == 1
    frames = list(RecordingReader(path).frames())
    ticks = frames[::STRIDE]
    T = len(ticks)
    assert e.n_frames == T and e.valid.all()
    assert e.z_top.shape == (T, 128, 16, 16) and e.z_top.dtype == np.float16
    assert e.z_wrist.shape == (T, 2, 128, 16, 16)
    assert e.q.shape == e.tau.shape == e.action.shape == (T, 2, 7)
    k = 3
    fr = ticks[k].frame
    for a, arm in enumerate(ARMS):
        np.testing.assert_allclose(e.q[k, a], fr.arms[arm].q, rtol=1e-6)
        np.testing.assert_allclose(e.tau[k, a], fr.arms[arm].tau, rtol=1e-6)
        pol = fr.policy[arm]
        np.testing.assert_allclose(e.action[k, a], pol.chunk[pol.chunk_step], rtol=1e-6)
        assert e.chunk_step[k, a] == pol.chunk_step and e.policy_id[k, a] == pol.policy_id
    assert list(e.seq) == [r.frame.seq for r in ticks]
    enc = make_monitor_encoder("effnet")  # the wrist views at the wrist_size setting
    np.testing.assert_allclose(e.z_top[k].astype(np.float32), enc.encode([fr.top])[0], atol=2e-2)
    zw = enc.encode_wrist([fr.wrist["right"]])[0]
    np.testing.assert_allclose(e.z_wrist[k, 1].astype(np.float32), zw, atol=2e-2)


def test_build_samples_windows(dataset, cache_dir):
    manifest = load_manifest(dataset)
    cache = LatentCache(cache_dir, make_monitor_encoder("effnet"), stride=STRIDE, progress=False)
    entries = cache.entries([dataset / e["path"] for e in episodes(manifest, "train")])
    s = build_samples(entries, "right", L=4)
    assert len(s) == sum(e.n_frames - 4 for e in entries)
    b = s.batch([0, len(s) - 1])
    assert b["b_hist"].shape == b["zw_hist"].shape == (2, 4, 128, 16, 16)
    assert b["states"].shape == (2, 5, 14) and b["actions"].shape == (2, 4, 7)
    e_i, t = s.index[0]
    e = entries[e_i]
    assert t == 4
    np.testing.assert_array_equal(b["b_hist"][0, -1].numpy(), e.z_top[t - 1].astype(np.float32))
    np.testing.assert_array_equal(b["z"][0].numpy(), e.z_top[t].astype(np.float32))
    np.testing.assert_array_equal(b["zw_hist"][0, -1].numpy(), e.z_wrist[t, 1].astype(np.float32))
    np.testing.assert_array_equal(b["states"][0, -1, :7].numpy(), e.q[t, 0])  # left first
    np.testing.assert_array_equal(b["states"][0, -1, 7:].numpy(), e.q[t, 1])
    np.testing.assert_array_equal(b["actions"][0].numpy(), e.action[t - 3 : t + 1, 1])
    # an invalid tick removes every window that would read it
    e.valid[6] = False
    fewer = build_samples(entries, "right", L=4)
    assert len(fewer) == len(s) - 5


def test_no_train_split_fails_clearly(tmp_path):
    from patchmon.errors import DatasetError

    with pytest.raises(DatasetError, match="patchmon sim dataset"):
        train_dynamics(tmp_path, tmp_path / "x.pt", arm="left", training=tiny(epochs=1), **RUN)


def test_patchmon_train_reads_latents_from_the_cache_dir_it_is_given(
    trained, dataset, cache_dir, tmp_path
):
    """``patchmon train --cache-dir``: a PATCH checkpoint fitted from the latents another run
    (here the fixture's training, at the same stride) already cached there — nothing is
    encoded again, and the default cache folder under the dataset is not created.
    (``trained`` is what filled ``cache_dir``.)"""
    from backend.cli import main
    from monitor.patch import PatchMonitor

    out = tmp_path / "patch.pt"
    args = ["train", "--data", str(dataset), "--out", str(out), "--cache-dir", str(cache_dir)]
    args += ["--epochs", "1", "--stride", str(STRIDE), "--threads", "1", "--effort-gate", "12"]
    try:
        main(args)
    except SystemExit as exc:
        assert not exc.code
    mon = PatchMonitor.from_checkpoint(out)
    arms = mon.extra["train_summary"]["arms"]
    assert set(arms) == set(ARMS)
    assert all(s["frames_encoded"] == 0 for s in arms.values())
    assert not (dataset / "train" / ".latent_cache").exists()
    # --effort-gate keeps the gate asked for and notes the fitted one beside it
    assert mon.config.latch.effort_gate == 12.0
    fitted = round(mon.config.effort_gate_margin * mon.extra["train_summary"]["effort_max"], 3)
    assert f"set to 12 N·m (the fit on D_train gave {fitted:g})" in mon.extra["effort_gate_note"]


def test_training_settings_have_one_home():
    """Every fit's defaults are :class:`TrainingConfig`'s; a change by name is checked, and a
    dynamics preset may be named."""
    from monitor.dynamics import DynamicsConfig
    from patchmon.errors import ConfigError
    from patchmon.settings import DEFAULTS

    t = TrainingConfig()
    assert (t.epochs, t.batch_size, t.lr, t.stride, t.seed) == (
        8,
        32,
        1e-3,
        DEFAULTS.monitor_stride,
        0,
    )
    assert t.dynamics == DynamicsConfig.light(log_sigma_min=-2.5)
    assert t.with_changes(dynamics="paper", epochs=2) == TrainingConfig(
        dynamics=DynamicsConfig.paper(), epochs=2
    )
    with pytest.raises(TypeError, match="unknown training settings"):
        t.with_changes(epoch=2)
    with pytest.raises(ConfigError, match="unknown dynamics"):
        t.with_changes(dynamics="huge")
    for bad in ({"epochs": 0}, {"lr": 0.0}, {"stride": 0}, {"val_fraction": 1.0}):
        with pytest.raises(ConfigError, match="training needs"):
            TrainingConfig(**bad)


def test_patchmon_train_shows_the_training_configs_defaults():
    """`patchmon train` lists its defaults at import (typer needs them then, before torch is
    loaded); they are TrainingConfig's, so the CLI cannot drift from the one home."""
    import inspect

    from backend.cli.train import train

    d = {k: p.default for k, p in inspect.signature(train).parameters.items()}
    t = TrainingConfig()
    assert (d["epochs"], d["batch_size"], d["lr"], d["seed"], d["stride"]) == (
        t.epochs,
        t.batch_size,
        t.lr,
        t.seed,
        t.stride,
    )
    assert d["log_sigma_min"] == t.dynamics.log_sigma_min and d["dynamics"] == "light"
    assert t.dynamics == DynamicsConfig.light(log_sigma_min=d["log_sigma_min"])


def test_one_fit_entry_for_monitor_fit_and_settings_by_name(trained, dataset, cache_dir, tmp_path):
    """``fit_patch`` is the one fitting entry: ``PatchMonitor.fit`` re-fits through it, and
    training settings given by name are the same fit as the config object — the same F_θ
    weights, calibration and fitted gate, bit for bit (``trained`` filled the latent cache)."""
    from monitor.patch import PatchMonitor, fit_patch

    out = tmp_path / "a.pt"
    a, summary = fit_patch(dataset, out, training=tiny(epochs=1), cache_dir=cache_dir, **RUN)
    assert not (tmp_path / "a.work").exists()  # the per-arm checkpoints are gone once saved
    assert set(summary["arms"]) == set(ARMS) and summary["stride"] == STRIDE
    b = PatchMonitor.from_checkpoint(out)
    b.fit(dataset, training=tiny(epochs=1), cache_dir=cache_dir, **RUN)
    c, _ = fit_patch(dataset, training=TINY, epochs=1, cache_dir=cache_dir, **RUN)
    for m in (b, c):
        assert m.config == a.config and m.calibration == a.calibration
        for arm in ARMS:
            sa, sm = a.models[arm].state_dict(), m.models[arm].state_dict()
            assert all(torch.equal(sa[k], sm[k]) for k in sa)
    assert a.config.stride == STRIDE and a.config.latch.effort_gate == pytest.approx(
        round(1.25 * summary["effort_max"], 3)
    )
