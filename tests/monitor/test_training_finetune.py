"""Fine-tuning F_θ from a parent PATCH checkpoint (``fit_patch(init_from=...)``,
``train_dynamics(init_state=...)``, ``patchmon train --init-from``), and the hooks a background
job drives a fit with: progress per batch, cancellation at a batch, resume after it."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

from drivers.sim.dataset import DatasetSizes, build_dataset  # noqa: E402
from monitor.base import read_blob  # noqa: E402
from monitor.dynamics import DynamicsConfig  # noqa: E402
from monitor.patch import PatchMonitor, fit_patch  # noqa: E402
from monitor.training import (  # noqa: E402
    TrainingCancelled,
    TrainingConfig,
    TrainingError,
    train_dynamics,
)
from patchmon.contracts import ARMS  # noqa: E402
from patchmon.errors import CheckpointError  # noqa: E402

torch.set_num_threads(1)

STRIDE = 2
TINY = TrainingConfig(
    dynamics=DynamicsConfig.light(hidden=32, n_res=1), batch_size=8, lr=3e-3, stride=STRIDE
)
RUN = {"progress": False, "threads": 1}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Two real 1.5 s C1 recordings of the simulated cell in split 'train'."""
    root = tmp_path_factory.mktemp("dtrain")
    sizes = DatasetSizes(
        train=2, clean=0, eval_per_class=0, rack=0, unseen_per_class=0, unseen_rack=0, seconds=1.5
    )
    build_dataset(root, sizes, workers=1)
    return root


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("latent_cache")


@pytest.fixture(scope="module")
def parent(dataset, cache_dir, tmp_path_factory) -> Path:
    """A PATCH checkpoint fitted from scratch for 2 epochs."""
    out = tmp_path_factory.mktemp("parent") / "parent.pt"
    fit_patch(dataset, out, training=TINY.with_changes(epochs=2), cache_dir=cache_dir, **RUN)
    return out


def _arm(mon: PatchMonitor, arm: str = "left") -> dict:
    return mon.extra["train_summary"]["arms"][arm]


def test_fine_tuning_starts_from_the_parents_weights(parent, dataset, cache_dir, tmp_path):
    """The child's validation NLL before its first step is the parent's after its last epoch
    (same weights, same validation windows); a fit from scratch starts elsewhere. The latents
    come from the cache, the summary names the parent, and the child's weights moved."""
    before = PatchMonitor.from_checkpoint(parent)
    child, summary = fit_patch(
        dataset,
        tmp_path / "child.pt",
        training=TINY.with_changes(epochs=1, lr=3e-4),
        cache_dir=cache_dir,
        init_from=parent,
        **RUN,
    )
    assert summary["init_from"] == str(parent)
    for arm in ARMS:
        p, c = _arm(before, arm), summary["arms"][arm]
        assert c["frames_encoded"] == 0
        assert c["initial_val_nll"] == pytest.approx(p["history"][-1]["val_nll"], rel=1e-6)
        assert [h["epoch"] for h in c["history"]] == [1]
        w0, w1 = before.models[arm].state_dict(), child.models[arm].state_dict()
        assert any(not torch.equal(w0[k], w1[k]) for k in w0)
        # the parent's normalisation statistics are kept
        assert torch.equal(w0["state_mean"], w1["state_mean"])
    scratch, _ = fit_patch(
        dataset,
        tmp_path / "scratch.pt",
        training=TINY.with_changes(epochs=1),
        cache_dir=cache_dir,
        **RUN,
    )
    first = _arm(scratch)["initial_val_nll"]
    assert first > _arm(before)["history"][-1]["val_nll"]
    assert "init_from" not in scratch.extra["train_summary"]


def test_a_parent_of_another_shape_is_refused(parent, dataset, cache_dir, tmp_path):
    other = TINY.with_changes(epochs=1, dynamics=DynamicsConfig.light(hidden=16, n_res=1))
    with pytest.raises(TrainingError, match="another shape.*hidden"):
        fit_patch(
            dataset, tmp_path / "x.pt", training=other, cache_dir=cache_dir, init_from=parent, **RUN
        )
    with pytest.raises(CheckpointError, match="not found"):
        fit_patch(
            dataset,
            tmp_path / "y.pt",
            training=TINY,
            cache_dir=cache_dir,
            init_from=tmp_path / "none.pt",
            **RUN,
        )


def test_hooks_change_nothing_and_cancel_then_resume_visits_the_same_epochs(
    parent, dataset, cache_dir, tmp_path
):
    """The default path and the hooked one (progress, a cancel that never fires) give the same
    losses bit for bit; a cancel at batch k raises :class:`TrainingCancelled` with the last
    finished epoch's checkpoint kept, and resuming it gives the uninterrupted run's history."""
    tc = TINY.with_changes(epochs=3)
    plain = train_dynamics(
        dataset, tmp_path / "plain.pt", arm="left", training=tc, cache_dir=cache_dir, **RUN
    )
    seen: list[tuple[str, int, int, str]] = []
    hooked = train_dynamics(
        dataset,
        tmp_path / "hooked.pt",
        arm="left",
        training=tc,
        cache_dir=cache_dir,
        on_progress=lambda *a: seen.append(a),
        cancelled=lambda: False,
        **RUN,
    )
    assert hooked.train_nll == plain.train_nll and hooked.val_nll == plain.val_nll
    assert "init_digest" not in torch.load(plain.checkpoint, weights_only=True)  # as before
    stages = {s for s, *_ in seen}
    assert stages == {"encode", "train left"}
    enc = [(d, t) for s, d, t, _ in seen if s == "encode"]
    assert enc[-1][0] == enc[-1][1] > 0  # cache hits count as done
    train = [(d, t) for s, d, t, _ in seen if s == "train left"]
    per_epoch = -(-plain.n_train_windows // tc.batch_size)
    assert train[-1] == (3 * per_epoch, 3 * per_epoch)
    assert [d for d, _ in train] == list(range(1, 3 * per_epoch + 1))

    # cancel in the second epoch: after its first batch
    out = tmp_path / "cut.pt"
    last: list[tuple] = []

    def in_epoch_2() -> bool:
        return bool(last) and last[-1][0] == "train left" and last[-1][1] > per_epoch

    with pytest.raises(TrainingCancelled, match="epoch 2/3"):
        train_dynamics(
            dataset,
            out,
            arm="left",
            training=tc,
            cache_dir=cache_dir,
            on_progress=lambda *a: last.append(a),
            cancelled=in_epoch_2,
            **RUN,
        )
    assert torch.load(out, weights_only=True)["epoch"] == 1
    resumed = train_dynamics(
        dataset, out, arm="left", training=tc, cache_dir=cache_dir, resume=True, **RUN
    )
    assert resumed.resumed_from_epoch == 1
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3]
    assert [h["train_nll"] for h in resumed.history] == pytest.approx(plain.train_nll, rel=1e-5)
    assert resumed.val_nll == pytest.approx(plain.val_nll, rel=1e-5)


def test_a_fine_tuned_checkpoint_is_not_resumed_as_a_fresh_fit(
    parent, dataset, cache_dir, tmp_path
):
    blob = read_blob(parent)
    init = {**blob["models"]["left"], "encoder": blob["encoder"]}
    out = tmp_path / "ft.pt"
    tc = TINY.with_changes(epochs=1)
    train_dynamics(
        dataset, out, arm="left", training=tc, cache_dir=cache_dir, init_state=init, **RUN
    )
    with pytest.raises(TrainingError, match="cannot resume.*init_digest"):
        train_dynamics(
            dataset,
            out,
            arm="left",
            training=tc.with_changes(epochs=2),
            cache_dir=cache_dir,
            resume=True,
            **RUN,
        )
    again = train_dynamics(
        dataset,
        out,
        arm="left",
        training=tc.with_changes(epochs=2),
        cache_dir=cache_dir,
        init_state=init,
        resume=True,
        **RUN,
    )
    assert again.resumed_from_epoch == 1 and len(again.history) == 2


def test_patchmon_train_init_from(parent, dataset, cache_dir, tmp_path):
    from backend.cli import main

    out = tmp_path / "cli.pt"
    args = ["train", "--data", str(dataset), "--out", str(out), "--cache-dir", str(cache_dir)]
    args += ["--epochs", "1", "--stride", str(STRIDE), "--threads", "1", "--lr", "3e-4"]
    with pytest.raises(SystemExit) as exc:
        main([*args, "--init-from", str(tmp_path / "missing.pt")])
    assert exc.value.code == 2 and not out.exists()
    # a parent and its child through the CLI (its light F_θ)
    first = tmp_path / "cli-parent.pt"
    for a in ([*args[:4], str(first), *args[5:]], [*args, "--init-from", str(first)]):
        with pytest.raises(SystemExit) as exc:
            main(a)
        assert not exc.value.code
    child = PatchMonitor.from_checkpoint(out)
    assert child.extra["train_summary"]["init_from"] == str(first)
    p = PatchMonitor.from_checkpoint(first)
    assert _arm(child)["initial_val_nll"] == pytest.approx(_arm(p)["history"][-1]["val_nll"])
    # the CLI's light F_θ is not the tiny parent's: refused in one line
    with pytest.raises(SystemExit) as exc:
        main([*args, "--init-from", str(parent), "--force"])
    assert exc.value.code == 2
