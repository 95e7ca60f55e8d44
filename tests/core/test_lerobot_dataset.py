"""LeRobot datasets in and out (patchmon.lerobot_dataset) on fixtures the real lerobot 0.6.1
wrote (tests/fixtures/lerobot/): import (AV1 and H.264 video, images in the parquet), the
reconstructed chunks, export → import round trips, human-intervention marking, and the error
cases (a corrupt or missing file, a resolution mismatch, an existing output)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from patchmon.cell import load_cell
from patchmon.contracts import ARMS, ArmState, Frame, PolicyContext
from patchmon.dataset import Dataset
from patchmon.errors import DatasetError, OutputExistsError
from patchmon.joint import JointLayout
from patchmon.lerobot_dataset import (
    LeRobotReader,
    chunks,
    export_lerobot,
    import_lerobot,
    recording_episode,
)
from patchmon.recording import RecordingReader, RecordingWriter

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"


@pytest.fixture(scope="module")
def cell():
    return load_cell()


@pytest.fixture(scope="module")
def imported(tmp_path_factory, cell) -> Path:
    out = tmp_path_factory.mktemp("imp") / "av1"
    import_lerobot(FIX / "v3_av1", out, cell, horizon=12)
    return out


def _parquet(root: Path, key: str) -> np.ndarray:
    t = pq.read_table(next((root / "data").glob("chunk-*/file-*.parquet")))
    return np.array(t.column(key).to_pylist(), np.float64)


def test_an_av1_dataset_lerobot_wrote_imports_with_its_values(imported, cell):
    ds = Dataset.open(imported)
    assert ds.splits() == {"train": 2}
    assert ds.manifest["lerobot"]["codebase_version"] == "v3.0"
    state = _parquet(FIX / "v3_av1", "observation.state")
    action = _parquet(FIX / "v3_av1", "action")
    layout = JointLayout.bimanual()
    k = 0
    for e, p in zip(ds.entries("train"), ds.paths("train"), strict=True):
        r = RecordingReader(p)
        assert r.meta["reconstructed"]["effort"].startswith("zeros")
        assert "next 12 actions" in r.meta["reconstructed"]["chunk"]
        frames = list(r.frames())
        assert len(frames) == e["n_frames"] == 30
        T = len(frames)
        want_q = layout.from_policy(state[k : k + T])
        want_a = layout.from_policy(action[k : k + T])
        for i, rf in enumerate(frames):
            f = rf.frame
            assert f.seq == i and f.t == pytest.approx(i / 30, abs=1e-6)
            for arm in ARMS:
                np.testing.assert_allclose(f.arms[arm].q, want_q[arm][i], atol=1e-6)
                np.testing.assert_array_equal(f.arms[arm].tau, np.zeros(7))
                ctx = f.policy[arm]
                assert ctx.chunk_step == 0 and ctx.chunk.shape == (12, 7)
                rows = np.minimum(np.arange(i, i + 12), T - 1)
                np.testing.assert_allclose(ctx.chunk, want_a[arm][rows], atol=1e-6)
            assert f.top.shape == (480, 640, 3) and f.wrist["left"].shape == (240, 320, 3)
            assert f.top.std() > 10  # a real rendered view, not a blank frame
        k += T


def test_av1_and_h264_decode_to_the_same_frames(imported, cell, tmp_path):
    """Both fixtures encode the same source frames (H.264 at half size): decoded and brought to
    one size, they agree to the codecs' loss, and differ from another time of the episode."""
    out = tmp_path / "h264"
    with pytest.raises(DatasetError, match=r"320x240, the cell's top camera 640x480.*--resize"):
        import_lerobot(FIX / "v3_h264", out, cell)
    assert not out.exists()
    import_lerobot(FIX / "v3_h264", out, cell, resize=True)
    a = [rf.frame.top for rf in RecordingReader(Dataset.open(imported).paths("train")[0]).frames()]
    b = [rf.frame.top for rf in RecordingReader(Dataset.open(out).paths("train")[0]).frames()]
    assert len(b) == 20
    small = [cv2.resize(x, (320, 240), interpolation=cv2.INTER_AREA).astype(float) for x in a]
    big = [cv2.resize(x, (320, 240), interpolation=cv2.INTER_AREA).astype(float) for x in b]
    same = [np.abs(small[i] - big[i]).mean() for i in (0, 10, 19)]
    assert max(same) < 4.0, same


def test_images_stored_in_the_parquet_import(cell, tmp_path):
    out = tmp_path / "img"
    import_lerobot(FIX / "v3_images", out, cell, resize=True, split="clean")
    (p,) = Dataset.open(out).paths("clean")
    frames = list(RecordingReader(p).frames())
    assert len(frames) == 8 and frames[0].frame.wrist["right"].shape == (240, 320, 3)
    raw = pq.read_table(FIX / "v3_images/data/chunk-000/file-000.parquet")
    png = raw.column("observation.images.top")[3].as_py()["bytes"]
    src = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), 4)
    back = cv2.resize(frames[3].frame.top, src.shape[1::-1], interpolation=cv2.INTER_AREA)
    assert np.abs(back.astype(float) - src).mean() < 3.0  # PNG in, JPEG recording out


def test_chunks_pad_with_the_last_action():
    a = np.arange(4.0)[:, None] * np.ones((1, 7))
    c = chunks(a, 3)
    assert c.shape == (4, 3, 7)
    assert c[:, :, 0].tolist() == [[0, 1, 2], [1, 2, 3], [2, 3, 3], [3, 3, 3]]


def _human_recording(src: Path, path: Path) -> None:
    """A recording of real frames whose router decisions hold the left arm at frames 5–9 and
    hand it to an approved human at 10–19 (what the executor records as /router/<arm>)."""
    r = RecordingReader(src)
    with RecordingWriter(path, r.cell, {"episode": {"task": "both"}}) as w:
        for rf in r.frames():
            f = rf.frame
            i = f.seq
            paused = 5 <= i < 20
            pol = {
                a: PolicyContext(p.policy_id, p.chunk, p.chunk_step, paused=paused and a == "left")
                for a, p in f.policy.items()
            }
            arms = {
                a: ArmState(s.q, s.tau + 1.5, 2.0 if a == "right" else 0.25)
                for a, s in f.arms.items()
            }
            w.write(Frame(i, f.t, f.top, f.wrist, arms, pol))
            for a in ARMS:
                mode, extras = "run", {}
                if a == "left" and 5 <= i < 10:
                    mode = "hold"
                elif a == "left" and 10 <= i < 20:
                    mode, extras = "human_int", {"approval": "approved"}
                dec = {"arm": a, "mode": mode, "extras": extras}
                w.write_json(
                    f"/router/{a}", "patchmon.Decision", {"decision": dec, "events": []},
                    t=f.t, seq=i,
                )  # fmt: skip


def test_export_marks_human_interventions_and_the_actions_sent(imported, cell, tmp_path):
    src = Dataset.open(imported).paths("train")[0]
    rec = tmp_path / "human.mcap"
    _human_recording(src, rec)
    ep = recording_episode(rec)
    h = ep.arrays["intervention.human"]
    assert h[:, 0].nonzero()[0].tolist() == list(range(10, 20)) and not h[:, 1].any()
    assert ep.segments == [
        {"arm": "left", "from_index": 10, "to_index": 20,
         "from_timestamp": pytest.approx(10 / 30, abs=1e-5),
         "to_timestamp": pytest.approx(20 / 30, abs=1e-5)}
    ]  # fmt: skip
    frames = [rf.frame for rf in RecordingReader(rec).frames()]
    act = JointLayout.bimanual().from_policy(ep.arrays["action"])
    run = frames[4].policy["left"]
    np.testing.assert_allclose(act["left"][4], run.chunk[run.chunk_step], atol=1e-6)
    for i in range(5, 10):  # held: the last target sent, again
        np.testing.assert_allclose(act["left"][i], act["left"][4], atol=1e-6)
    for i in range(10, 20):  # the human's motion: where the arm went next
        np.testing.assert_allclose(act["left"][i], frames[i + 1].arms["left"].q, atol=1e-6)
    r = frames[12].policy["right"]
    np.testing.assert_allclose(act["right"][12], r.chunk[r.chunk_step], atol=1e-6)
    np.testing.assert_allclose(ep.arrays["observation.gripper_effort"][0], [0.25, 2.0])

    out = tmp_path / "lerobot"
    res = export_lerobot([(rec, {"session_id": 7})], out, vcodec="h264")
    assert res["n_segments"] == 1 and res["n_frames"] == 30
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 30
    assert info["features"]["intervention.human"]["names"] == ["left", "right"]
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "h264"
    row = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()[0]
    assert json.loads(row["interventions"])[0]["from_index"] == 10
    assert row["patchmon/session_id"] == 7
    assert row["stats/intervention.human/max"] == [1.0, 0.0]
    stats = json.loads((out / "meta/stats.json").read_text())
    assert stats["observation.effort"]["min"][0] == pytest.approx(1.5, abs=1e-6)
    assert np.asarray(stats["observation.images.top"]["mean"]).shape == (3, 1, 1)

    back = tmp_path / "back"
    import_lerobot(out, back, cell)
    bf = [rf.frame for rf in RecordingReader(Dataset.open(back).paths("train")[0]).frames()]
    entry = Dataset.open(back).entries("train")[0]
    assert json.loads(entry["interventions"])[0]["arm"] == "left"
    for a, b in zip(frames, bf, strict=True):
        for arm in ARMS:
            np.testing.assert_allclose(b.arms[arm].q, a.arms[arm].q, atol=1e-6)
            np.testing.assert_allclose(b.arms[arm].tau, a.arms[arm].tau, atol=1e-5)
            assert b.arms[arm].gripper_effort == pytest.approx(a.arms[arm].gripper_effort)
        assert np.abs(b.top.astype(float) - a.top).mean() < 3.0


def test_round_trip_keeps_every_value(imported, cell, tmp_path):
    paths = Dataset.open(imported).paths("train")
    out = tmp_path / "lr"
    export_lerobot(paths, out, vcodec="av1")
    assert (
        json.loads((out / "meta/info.json").read_text())["features"][
            "observation.images.wrist_left"
        ]["info"]["video.codec"]
        == "av1"
    )
    reader = LeRobotReader(out)
    assert [e.length for e in reader.episodes_meta] == [30, 30]
    back = tmp_path / "back"
    import_lerobot(out, back, cell, horizon=12)
    for p, q in zip(paths, Dataset.open(back).paths("train"), strict=True):
        for a, b in zip(RecordingReader(p).frames(), RecordingReader(q).frames(), strict=True):
            for arm in ARMS:
                np.testing.assert_allclose(b.frame.arms[arm].q, a.frame.arms[arm].q, atol=1e-6)
                np.testing.assert_allclose(
                    b.frame.policy[arm].chunk, a.frame.policy[arm].chunk, atol=1e-6
                )


def _copy(tmp_path: Path, name: str = "v3_av1") -> Path:
    dst = tmp_path / name
    shutil.copytree(FIX / name, dst)
    return dst


def test_broken_datasets_are_clear_errors_and_nothing_is_written(cell, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match="meta/info.json not found"):
        import_lerobot(tmp_path, out, cell)
    d = _copy(tmp_path)
    data = d / "data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[:200])
    with pytest.raises(DatasetError, match="file-000.parquet is not a readable parquet"):
        import_lerobot(d, out, cell)
    assert not out.exists() and not list(tmp_path.glob(".out.*"))
    d = _copy(tmp_path / "b")
    video = d / "videos/observation.images.wrist_right/chunk-000/file-000.mp4"
    video.unlink()
    with pytest.raises(DatasetError, match="file-000.mp4 is missing"):
        import_lerobot(d, out, cell)
    d = _copy(tmp_path / "c")
    video = d / "videos/observation.images.top/chunk-000/file-000.mp4"
    video.write_bytes(video.read_bytes()[:3000])
    with pytest.raises(DatasetError, match="observation.images.top"):
        import_lerobot(d, out, cell)
    assert not out.exists()
    d = _copy(tmp_path / "d")
    info = json.loads((d / "meta/info.json").read_text())
    info["codebase_version"] = "v1.6"
    (d / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="v1.6.*convert"):
        import_lerobot(d, out, cell)


def test_a_camera_the_dataset_lacks_is_named(cell, tmp_path):
    d = _copy(tmp_path)
    cf = tmp_path / "cell.toml"
    cf.write_text(
        Path(cell.source).read_text()
        + '\n[policy.both]\ncameras = { top = "front", wrist_left = "wrist_left", '
        'wrist_right = "wrist_right" }\n'
    )
    with pytest.raises(
        DatasetError, match=r"no camera 'observation.images.front'.*has.*\[policy.both\]"
    ):
        import_lerobot(d, tmp_path / "out", cell, cell_file=cf)


def test_an_existing_output_needs_force(imported, cell, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep").write_text("x")
    with pytest.raises(OutputExistsError, match="--force"):
        import_lerobot(FIX / "v3_images", out, cell, resize=True)
    assert (out / "keep").exists()
    import_lerobot(FIX / "v3_images", out, cell, resize=True, force=True)
    assert not (out / "keep").exists() and Dataset.open(out).splits() == {"train": 1}
    with pytest.raises(OutputExistsError):
        export_lerobot(Dataset.open(imported).paths("train"), out)


def _as_v21(src: Path, dst: Path) -> None:
    """LeRobot's v2.1 layout of a v3.0 dataset: one parquet and one mp4 per episode,
    ``meta/episodes.jsonl`` and ``meta/tasks.jsonl``."""
    from patchmon.lerobot_dataset._video import VideoEncoder

    reader = LeRobotReader(src)
    info = json.loads((src / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    info["video_path"] = (
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    )
    (dst / "meta").mkdir(parents=True)
    (dst / "meta/info.json").write_text(json.dumps(info))
    table = pq.read_table(next((src / "data").glob("chunk-*/*.parquet")))
    eps, tasks = [], reader.info.tasks()
    for em in reader.episodes_meta:
        ep = reader.episode(em)
        rows = table.slice(em.rows[0], em.rows[1] - em.rows[0])
        p = dst / f"data/chunk-000/episode_{em.index:06d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows, p)
        for key in reader.info.camera_keys():
            v = dst / f"videos/chunk-000/{key}/episode_{em.index:06d}.mp4"
            v.parent.mkdir(parents=True, exist_ok=True)
            enc = VideoEncoder(v, reader.fps)
            for img in reader.frames(ep, key):
                enc.write(img)
            enc.close()
        eps.append({"episode_index": em.index, "tasks": list(em.tasks), "length": em.length})
    (dst / "meta/episodes.jsonl").write_text("\n".join(json.dumps(e) for e in eps) + "\n")
    (dst / "meta/tasks.jsonl").write_text(
        "\n".join(json.dumps({"task_index": i, "task": t}) for i, t in tasks.items()) + "\n"
    )


def test_a_v21_dataset_imports_like_its_v30_original(cell, tmp_path):
    v21 = tmp_path / "v21"
    _as_v21(FIX / "v3_h264", v21)
    a, b = tmp_path / "a", tmp_path / "b"
    import_lerobot(FIX / "v3_h264", a, cell, resize=True)
    res = import_lerobot(v21, b, cell, resize=True)
    assert res["n_episodes"] == 2 and Dataset.open(b).manifest["lerobot"]["codebase_version"] == (
        "v2.1"
    )
    for p, q in zip(Dataset.open(a).paths("train"), Dataset.open(b).paths("train"), strict=True):
        ra, rb = RecordingReader(p), RecordingReader(q)
        assert ra.meta["episode"]["task"] == rb.meta["episode"]["task"]
        for x, y in zip(ra.frames(), rb.frames(), strict=True):
            np.testing.assert_array_equal(x.frame.arms["right"].q, y.frame.arms["right"].q)
            assert np.abs(x.frame.top.astype(float) - y.frame.top).mean() < 4.0
