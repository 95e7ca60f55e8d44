"""F_θ trained across processes (monitor/distributed.py, the distributed path of
monitor/training.py): real ``torch.distributed.run`` processes on gloo, one thread each, on a
tiny real D_train, against the one-process fit of the same seed."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from drivers.sim.dataset import DatasetSizes, build_dataset  # noqa: E402
from monitor.distributed import World, env_world, rank_shard  # noqa: E402
from monitor.dynamics import DynamicsConfig  # noqa: E402
from monitor.training import TrainingConfig, load_dynamics, train_dynamics  # noqa: E402
from patchmon.errors import ConfigError  # noqa: E402

pytestmark = pytest.mark.xdist_group("distributed_training")

ROOT = Path(__file__).resolve().parents[2]
# 19 training windows in batches of 8: the last batch (3 rows) splits 2 + 1, unequal shards
TINY = TrainingConfig(
    dynamics=DynamicsConfig.light(hidden=32, n_res=1), batch_size=8, lr=3e-3, stride=2, epochs=2
)
# Tolerance of the loss curve (NLL, nats, of order 1). Both runs do the same float32
# arithmetic on the same rows; only the order of the sums differs (a shard's NLL sum, the
# gradients' all-reduce). Measured on this config: ≤ 1e-7 on the losses of all steps. What a
# wrong distributed step does here, measured likewise: the mean of the two unequal shards'
# means as the loss moves the curve by 3e-3 at the third step; a gradient W times too large
# (Adam undoes most of it, but not its ε) by 3e-5 at the third. 1e-5 is 100× the float noise
# and below both.
LOSS_ATOL = 1e-5


def assert_weights_close(one: dict, two: dict, *, lr: float, steps: int) -> None:
    """The 2-process weights against the 1-process ones. Adam moves every weight by about
    ``lr`` a step whatever its gradient's size, so a weight whose gradient is float noise
    (≈ 0: a unit that barely takes part) moves by ``lr`` × the noise's sign and relative size,
    and the two runs' noise differs (the sums' order): such a weight may differ by up to ``lr``
    a step. Every tensor as a whole stays within 1e-3 of its norm (or, for a small tensor, 1e-2
    of the most Adam moves it: ``lr`` × steps × √n; a fresh clone's run measured 2e-5 on a
    bias of norm 0.011, over 1e-3 of it), and at most 1 in 10 of its
    elements differ by more than 1e-5 (measured: ≤ 3e-7 on a development run; on a fresh
    clone's run 0.9 % of the tiny F_θ's ``ctx_mlp.2.weight`` and 3.5 % of the ``light`` one's
    ``ctx_mlp.0.weight`` — whole rows, one barely used unit each — by 1e-5 to 2e-5). Either
    wrong step of the loss test fails it (measured: 9 in 10 weights moved by more than 1e-5, a
    tensor by 1e-2 of its norm)."""
    assert one.keys() == two.keys()
    for k in one:
        a, b = one[k].double(), two[k].double()
        d = (a - b).abs()
        assert float(d.max()) <= lr * steps, k
        # the tensor's difference against its own size, or against the most Adam can move it
        # (lr a step and element) where the tensor is small (a bias of norm 0.01)
        scale = max(1e-3 * float(a.norm()), 1e-2 * lr * steps * a.numel() ** 0.5)
        assert float(d.norm()) <= scale, k
        assert float((d > 1e-5).double().mean()) <= 0.1, k


WORKER = """
import json, sys
import torch
from pathlib import Path
from monitor import training
from monitor.distributed import process_group
from monitor.dynamics import DynamicsConfig
from monitor.training import TrainingConfig, train_dynamics

data, out, cache, res = (Path(a) for a in sys.argv[1:5])
tc = TrainingConfig(
    dynamics=DynamicsConfig.light(hidden=32, n_res=1), batch_size=8, lr=3e-3, stride=2, epochs=2
)
seen = []
batch = training.WindowSamples.batch

def recorded(self, rows):  # the real batch, and which rows this rank drew to train on
    rows = [int(r) for r in rows]
    if not torch.is_inference_mode_enabled():  # validation and residuals run in inference
        seen.append(rows)
    return batch(self, rows)

training.WindowSamples.batch = recorded
with process_group() as world:
    kw = dict(arm="left", training=tc, cache_dir=cache, progress=False)
    s = train_dynamics(data, out, **kw)
    rows = list(seen)
    # a cancel that only rank 1 hears, at the first batch of epoch 2; then a resume (every rank
    # gets the same path: rank 0 alone writes it)
    cut, asked = out.with_name("cut.pt"), []
    per_epoch = -(-s.n_train_windows // tc.batch_size)
    def cancel_on_rank_1():
        asked.append(1)
        return world.rank == 1 and len(asked) > per_epoch
    try:
        train_dynamics(data, cut, cancelled=cancel_on_rank_1, **kw)
        stopped = None
    except training.TrainingCancelled as exc:
        stopped = str(exc)
    cut_epoch = torch.load(cut, weights_only=True)["epoch"]
    again = train_dynamics(data, cut, resume=True, **kw)
    Path(f"{res}.rank{world.rank}.json").write_text(json.dumps({
        "world": [world.rank, world.size, world.device], "steps": s.step_losses,
        "train_nll": s.train_nll, "val_nll": s.val_nll, "rows": rows,
        "n_train": s.n_train_windows, "summary_world": s.world_size,
        "stopped": stopped, "cut_epoch": cut_epoch, "resumed_from": again.resumed_from_epoch,
        "resumed_steps": again.step_losses, "resumed_train_nll": again.train_nll,
    }))
"""


def torchrun(nproc: int, *args: str | Path, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PATCHMON_THREADS": "1"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    cmd += [f"--nproc_per_node={nproc}", *map(str, args)]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Two real 1.5 s C1 recordings of the simulated cell in split 'train' (one validates)."""
    root = tmp_path_factory.mktemp("dtrain")
    sizes = DatasetSizes(
        train=2, clean=0, eval_per_class=0, rack=0, unseen_per_class=0, unseen_rack=0, seconds=1.5
    )
    build_dataset(root, sizes, workers=1)
    return root


@pytest.fixture(scope="module")
def one_process(dataset, tmp_path_factory):
    """Today's path: one process, one thread, its own latent cache."""
    d = tmp_path_factory.mktemp("one")
    return train_dynamics(
        dataset, d / "left.pt", arm="left", training=TINY, cache_dir=d / "cache",
        progress=False, threads=1,
    )  # fmt: skip


@pytest.fixture(scope="module")
def two_processes(dataset, tmp_path_factory):
    """The same fit in two torchrun processes, from an empty latent cache (rank 0 fills it
    while rank 1 waits)."""
    d = tmp_path_factory.mktemp("two")
    worker = d / "worker.py"
    worker.write_text(WORKER)
    done = torchrun(2, worker, dataset, d / "left.pt", d / "cache", d / "result")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    ranks = [json.loads((d / f"result.rank{r}.json").read_text()) for r in (0, 1)]
    return d, ranks


def test_two_processes_give_the_one_process_loss_curve(one_process, two_processes):
    _, (r0, r1) = two_processes
    assert r0["world"] == [0, 2, "cpu"] and r1["world"] == [1, 2, "cpu"]  # gloo on CPU
    assert r0["summary_world"] == 2 and one_process.world_size == 1
    n_steps = TINY.epochs * -(-one_process.n_train_windows // TINY.batch_size)
    assert len(one_process.step_losses) == n_steps == len(r0["steps"])
    # every rank reports the global batch's loss, and it is the 1-process one
    np.testing.assert_allclose(r0["steps"], r1["steps"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(r0["steps"], one_process.step_losses, rtol=0, atol=LOSS_ATOL)
    np.testing.assert_allclose(r0["train_nll"], one_process.train_nll, rtol=0, atol=LOSS_ATOL)
    np.testing.assert_allclose(r0["val_nll"], one_process.val_nll, rtol=0, atol=LOSS_ATOL)
    assert one_process.step_losses[-1] < one_process.step_losses[0] - 0.1  # it learns


def test_each_rank_trains_on_a_disjoint_shard_of_every_global_batch(one_process, two_processes):
    """The rows each rank drew: per step, rank 0's and rank 1's shards are disjoint and
    together the 1-process batch of that step (``numpy.random.default_rng([seed, epoch])``)."""
    _, (r0, r1) = two_processes
    n, bs = one_process.n_train_windows, TINY.batch_size
    steps = len(one_process.step_losses)
    k = 0
    for epoch in range(TINY.epochs):
        order = np.random.default_rng([TINY.seed, epoch]).permutation(n)
        for i in range(0, n, bs):
            a, b = r0["rows"][k], r1["rows"][k]
            assert not set(a) & set(b)
            assert a + b == order[i : i + bs].tolist()
            assert abs(len(a) - len(b)) <= 1
            k += 1
    assert k == steps


def test_a_cancel_on_one_rank_stops_every_rank_and_resume_continues_rank_0s_epoch(
    one_process, two_processes
):
    """Only rank 1's ``cancelled()`` says stop (first batch of epoch 2): both ranks raise at
    that batch, rank 0's checkpoint holds epoch 1; resuming it on both ranks gives the
    uninterrupted run's epoch 2, and the 1-process one."""
    _, ranks = two_processes
    per_epoch = -(-one_process.n_train_windows // TINY.batch_size)
    for r in ranks:
        assert r["stopped"] is not None and "epoch 2/2" in r["stopped"]
        assert r["cut_epoch"] == 1 and r["resumed_from"] == 1
        np.testing.assert_allclose(r["resumed_steps"], r["steps"][per_epoch:], rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            r["resumed_train_nll"], one_process.train_nll, rtol=0, atol=LOSS_ATOL
        )


def test_the_two_process_checkpoint_loads_near_the_one_process_weights(one_process, two_processes):
    d, _ = two_processes
    model2, ck2 = load_dynamics(d / "left.pt", arm="left")
    model1, ck1 = load_dynamics(one_process.checkpoint, arm="left")
    assert ck2["epoch"] == ck1["epoch"] == TINY.epochs
    assert ck2["train_episodes"] == ck1["train_episodes"]
    steps = len(one_process.step_losses)
    assert_weights_close(model1.state_dict(), model2.state_dict(), lr=TINY.lr, steps=steps)
    # only rank 0 wrote: the checkpoint, its residuals, rank 0's cache; no rank-1 leftovers
    written = sorted(p.name for p in d.iterdir() if p.suffix in (".pt", ".npz", ".part"))
    assert written == ["cut.pt", "cut.residuals.npz", "left.pt", "left.residuals.npz"]
    assert len(list((d / "cache").iterdir())) == 2  # both episodes, encoded once


def test_rank_shard_splits_a_batch_into_disjoint_contiguous_parts():
    rows = np.arange(10, 17)  # 7 rows
    parts = [rank_shard(rows, World(rank=r, size=3)) for r in range(3)]
    assert [p.tolist() for p in parts] == [[10, 11, 12], [13, 14], [15, 16]]
    assert rank_shard(rows, World()).tolist() == rows.tolist()
    assert [len(rank_shard(np.arange(1), World(rank=r, size=2))) for r in (0, 1)] == [1, 0]


def test_torchrun_environment_half_set_or_wrong_is_a_clear_error():
    assert env_world({}) is None
    full = dict(RANK="1", WORLD_SIZE="2", LOCAL_RANK="1", MASTER_ADDR="h", MASTER_PORT="1")
    assert env_world(full) == World(rank=1, size=2, local_rank=1)
    with pytest.raises(ConfigError, match="half set.*MASTER_ADDR, MASTER_PORT missing"):
        env_world({"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "0"})
    with pytest.raises(ConfigError, match="must be integers"):
        env_world({**full, "RANK": "one"})
    with pytest.raises(ConfigError, match="do not fit together"):
        env_world({**full, "RANK": "2"})


def test_patchmon_train_nproc_refuses_more_processes_than_cpus(dataset, tmp_path):
    from backend.cli import app

    runner = CliRunner()
    cpus = os.cpu_count() or 1
    out = tmp_path / "p.pt"
    base = ["train", "--data", str(dataset), "--out", str(out)]
    r = runner.invoke(app, [*base, "--nproc", str(cpus + 1)])
    assert r.exit_code != 0 and f"exceeds this machine's {cpus} CPU" in str(r.exception or "")
    r = runner.invoke(app, [*base, "--nproc", "0"])
    assert r.exit_code == 2 and "--nproc" in r.output
    assert not out.exists()


def test_the_relaunched_command_line_parses_to_the_same_options(dataset, tmp_path):
    """What ``patchmon train --nproc N`` hands torchrun gives the command its options again
    (``--nproc`` left out: the processes know they are N from torchrun's environment)."""
    import typer.main

    from backend.cli import app
    from backend.cli.train import _command_line

    group = typer.main.get_command(app)
    args = ["--data", str(dataset), "--out", str(tmp_path / "p.pt"), "--resume", "--lr", "3e-4"]
    args += ["--epochs", "3", "--effort-gate", "4.5", "--nproc", "2", "--force"]
    root = group.make_context("patchmon", ["train", *args])
    cmd = group.get_command(root, "train")
    ctx = cmd.make_context("train", list(args), parent=root)
    line = _command_line(ctx)
    assert line[0] == "train" and "--nproc" not in line
    again = cmd.make_context("train", line[1:], parent=root)
    assert again.params == {**ctx.params, "nproc": 1}


@pytest.mark.slow
def test_patchmon_train_nproc_2_writes_the_one_process_checkpoint(dataset, two_processes, tmp_path):
    """``patchmon train --nproc 2`` end to end (relaunched under torchrun; the latents come from
    the 2-process cache): one PATCH checkpoint, written by rank 0, whose left F_θ is the
    1-process fit of the same settings within the weight tolerance; nothing else left behind.
    One step an epoch (19 windows, batch 32: shards of 10 and 9)."""
    d, _ = two_processes
    out = tmp_path / "fit" / "patch.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    cmd = [sys.executable, "-m", "backend.cli", "train", "--data", str(dataset), "--out"]
    cmd += [str(out), "--epochs", "2", "--cache-dir", str(d / "cache"), "--threads", "1"]
    done = subprocess.run(
        [*cmd, "--nproc", "2"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "trained in 2 processes" in done.stdout
    assert done.stdout.count("PATCH checkpoint") == 1  # rank 0 alone prints
    assert sorted(p.name for p in out.parent.iterdir()) == ["patch.pt"]  # no work folder left
    from monitor.base import read_blob

    blob = read_blob(out)
    one = train_dynamics(
        dataset,
        tmp_path / "one" / "left.pt",
        arm="left",
        training=TrainingConfig(epochs=2, stride=2),
        cache_dir=d / "cache",
        progress=False,
        threads=1,
    )
    assert one.frames_encoded == 0 and len(one.step_losses) == 2
    hist = blob["extra"]["train_summary"]["arms"]["left"]["history"]
    np.testing.assert_allclose(
        [h["train_nll"] for h in hist], one.train_nll, rtol=0, atol=LOSS_ATOL
    )
    model1, _ = load_dynamics(one.checkpoint, arm="left")
    two = blob["models"]["left"]["state_dict"]
    assert_weights_close(model1.state_dict(), two, lr=1e-3, steps=2)
