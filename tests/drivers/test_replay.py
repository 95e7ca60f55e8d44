"""The replay driver against real recordings of the simulated cell (lossless PNG images)."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest

from drivers.base import make_driver
from drivers.replay import ReplayCell, ReplayError, ReplayExhaustedError
from drivers.sim.episode import EpisodeConfig, run_episode
from patchmon.cell import load_cell
from patchmon.contracts import ARMS
from patchmon.errors import DriverError, NotConnectedError
from patchmon.recording import RecordingWriter


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 0.5 s C4 episode written to MCAP, and the frames and truths as they were produced."""
    cfg = EpisodeConfig(scenario="C4", seed=14, target_arm="left", seconds=0.5)
    path = tmp_path_factory.mktemp("replay") / "c4.mcap"
    kept = []
    meta = {"source": "sim", "episode": asdict(cfg)}
    with RecordingWriter(path, load_cell(cfg.cell_path), meta, image_format="png") as writer:

        def sink(frame, truth) -> None:
            writer.write(frame, truth)
            kept.append((frame, truth))

        run_episode(cfg, sink)
    assert len(kept) == 15
    return path, kept


def test_replay_reads_the_recorded_observations(recorded):
    path, kept = recorded
    cell = make_driver("replay", path=path)
    assert isinstance(cell, ReplayCell)
    with cell:
        assert cell.meta["episode"]["scenario"] == "C4" and cell.n_frames == 15
        assert cell.cell.to_dict()["name"] == "sim-two-piper"
        for frame, truth in kept:
            assert not cell.exhausted
            obs = cell.read()
            assert obs.seq == frame.seq and obs.t == pytest.approx(frame.t, abs=1e-9)
            np.testing.assert_array_equal(obs.top, frame.top)
            assert cell.read() is not None and cell.read().seq == frame.seq  # reading is idempotent
            ctx = cell.policy_contexts()
            for arm in ARMS:
                np.testing.assert_array_equal(obs.wrist[arm], frame.wrist[arm])
                np.testing.assert_array_equal(obs.arms[arm].q, frame.arms[arm].q)
                np.testing.assert_array_equal(obs.arms[arm].tau, frame.arms[arm].tau)
                assert obs.arms[arm].gripper_effort == frame.arms[arm].gripper_effort
                np.testing.assert_array_equal(ctx[arm].chunk, frame.policy[arm].chunk)
                assert ctx[arm].chunk_step == frame.policy[arm].chunk_step
            assert cell.truth() == truth
            assert not hasattr(obs, "truth") and not hasattr(obs, "policy")
            # commands are ignored: a wild (but valid) action changes nothing that was recorded
            cell.send({arm: np.full(7, 3.0) for arm in ARMS})
        assert cell.exhausted and cell.frames_replayed == 15 and cell.error is None
        with pytest.raises(ReplayExhaustedError, match="no more frames: all 15 were replayed"):
            cell.read()
        with pytest.raises(ReplayExhaustedError):
            cell.send({arm: np.zeros(7) for arm in ARMS})
    assert issubclass(ReplayExhaustedError, DriverError)
    # a new connection replays from the start
    with cell:
        assert cell.read().seq == 0


def test_send_without_read_skips_a_frame_and_bad_actions_are_still_refused(recorded):
    path, kept = recorded
    with make_driver("replay", path=path) as cell:
        cell.send({arm: np.zeros(7) for arm in ARMS})
        cell.send({arm: np.zeros(7) for arm in ARMS})
        assert cell.read().seq == 2
        with pytest.raises(DriverError, match="not finite"):
            cell.send({arm: np.full(7, np.nan) for arm in ARMS})
        assert cell.read().seq == 2


def test_replay_needs_a_connection_and_a_recording(recorded, tmp_path):
    path, _ = recorded
    cell = make_driver("replay", path=path)
    with pytest.raises(NotConnectedError, match="replay driver before connect"):
        cell.read()
    with pytest.raises(NotConnectedError, match="before connect"):
        cell.truth()
    cell.disconnect()
    missing = make_driver("replay", path=tmp_path / "nope.mcap")
    with pytest.raises(ReplayError, match="nope.mcap"):
        missing.connect()
    assert not missing.is_connected
    junk = tmp_path / "junk.mcap"
    junk.write_text("not an mcap")
    with pytest.raises(ReplayError, match="not an MCAP file"):
        make_driver("replay", path=junk).connect()


def test_a_damaged_recording_plays_its_intact_frames_then_says_so(recorded, tmp_path):
    path, kept = recorded
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with make_driver("replay", path=cut) as cell:
        seqs = []
        while not cell.exhausted:
            obs = cell.read()
            np.testing.assert_array_equal(obs.top, kept[obs.seq][0].top)
            seqs.append(obs.seq)
            cell.send({arm: obs.arms[arm].q for arm in ARMS})
        assert 0 < len(seqs) < 15 and seqs == list(range(len(seqs)))
        assert cell.error is not None
        with pytest.raises(
            ReplayError, match=rf"stopped after {len(seqs)} intact frame\(s\):.*damaged.*byte"
        ):
            cell.read()
