"""Recordings addressed by path or URL (patchmon/recording/location.py) and read through fsspec
by RecordingReader: a real MCAP of a short real simulated session, read as a plain path, a
``file://`` URL, from fsspec's in-process ``memory://`` filesystem and as an open file."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import fsspec
import numpy as np
import pytest

from patchmon.errors import ConfigError
from patchmon.recording import RecordingError, RecordingReader, location


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """One second of the simulated cell, recorded (no monitor: the reader is under test)."""
    from backend.runtime.live import LiveConfig, LiveService
    from drivers.sim.session import SimSource
    from patchmon.clock import SimulatedClock

    data = tmp_path_factory.mktemp("location")
    cfg = LiveConfig(
        source=SimSource.of(seed=7, seconds=1.0),
        monitor="none",
        realtime=False,
        max_episodes=1,
        pause_s=0,
    )
    svc = LiveService(None, data, cfg, clock=SimulatedClock())
    svc.start()
    assert svc.join(120)
    (path,) = (data / "sessions").glob("*.mcap")
    return path


@pytest.fixture
def memory_url(recording) -> str:
    """The recording in fsspec's memory filesystem, under a name of this test's own."""
    url = f"memory://bucket-{uuid.uuid4().hex}/cell/{recording.name}"
    fsspec.filesystem("memory").pipe(url, recording.read_bytes())
    yield url
    fsspec.filesystem("memory").rm(url.removeprefix("memory://").split("/")[0], recursive=True)


def _signature(reader: RecordingReader) -> list[tuple[int, float, int]]:
    return [
        (rf.frame.seq, rf.frame.t, int(np.asarray(rf.frame.top, dtype=np.int64).sum()))
        for rf in reader.frames()
    ]


def test_references_parse_into_local_files_and_urls(tmp_path):
    plain = location.locate("data/sessions/x.mcap")
    assert (plain.protocol, plain.local, plain.is_local) == (
        None,
        Path("data/sessions/x.mcap"),
        True,
    )
    assert str(plain) == "data/sessions/x.mcap" and plain.name == "x.mcap"
    f = location.locate(f"file://{tmp_path}/x.mcap")
    assert (f.protocol, f.local) == ("file", tmp_path / "x.mcap")
    s3 = location.locate("s3://bucket/cell/x.mcap")
    assert (s3.protocol, s3.local, s3.name, str(s3)) == (
        "s3",
        None,
        "x.mcap",
        "s3://bucket/cell/x.mcap",
    )
    assert location.is_remote("memory://b/x.mcap") and not location.is_remote(tmp_path)
    assert str(location.locate("s3://b/p/").child("sim", "a.mcap")) == "s3://b/p/sim/a.mcap"
    assert location.locate(tmp_path).child("sim", "a.mcap").local == tmp_path / "sim" / "a.mcap"


@pytest.mark.parametrize(
    ("ref", "says"),
    [
        ("", "a recording is a path or a URL"),
        ("s3://", "names no object"),
        ("file://relative/x.mcap", "absolute path"),
        ("simplecache::s3://b/x.mcap", "chained fsspec URL"),
    ],
)
def test_bad_references_say_what_to_give(ref, says):
    with pytest.raises(ConfigError, match=says):
        location.locate(ref)


def test_a_protocol_without_its_package_names_the_package():
    with pytest.raises(ConfigError, match=r"s3:// needs the fsspec package s3fs: pip install s3fs"):
        RecordingReader("s3://bucket/cell/x.mcap")
    with pytest.raises(ConfigError, match=r"unknown storage protocol nosuchstore://"):
        location.exists("nosuchstore://bucket/x.mcap")


def test_a_child_name_cannot_climb_out():
    with pytest.raises(ConfigError, match="not a file or folder name"):
        location.locate("memory://b/p").child("..", "x.mcap")


def test_a_missing_recording_is_a_recording_error_naming_it(tmp_path):
    for ref in (
        tmp_path / "gone.mcap",
        f"file://{tmp_path}/gone.mcap",
        "memory://nobody/gone.mcap",
    ):
        with pytest.raises(RecordingError, match="gone.mcap") as err:
            RecordingReader(ref)
        assert "memory:/nobody" not in str(err.value)  # a URL keeps its //
        assert not location.exists(ref)
        with pytest.raises(RecordingError, match="missing"):
            location.open_recording(ref)


def test_path_file_url_memory_url_and_open_file_read_the_same_frames(recording, memory_url):
    want = _signature(RecordingReader(recording))
    assert len(want) == 30
    by_url = RecordingReader(f"file://{recording}")
    assert by_url.path == recording and _signature(by_url) == want
    remote = RecordingReader(memory_url)
    assert remote.path == memory_url and remote.n_frames == 30
    assert remote.cell.to_dict() == RecordingReader(recording).cell.to_dict()
    assert _signature(remote) == want
    with open(recording, "rb") as f:
        opened = RecordingReader(f)
        assert opened.n_frames == 30 and _signature(opened) == want
        assert not f.closed  # the caller's file stays the caller's


def test_a_truncated_remote_recording_reports_its_damage_by_url(recording):
    url = f"memory://cut-{uuid.uuid4().hex}/x.mcap"
    data = recording.read_bytes()
    fsspec.filesystem("memory").pipe(url, data[: len(data) // 2])
    reader = RecordingReader(url)
    frames = list(reader.frames())
    assert 0 < len(frames) < 30
    assert reader.error is not None and str(reader.error).startswith(url)


def test_size_exists_copy_and_delete_through_fsspec(recording, memory_url, tmp_path):
    n = recording.stat().st_size
    assert location.size(memory_url) == location.size(recording) == n
    assert location.exists(memory_url) and location.exists(f"file://{recording}")
    up = memory_url.rsplit("/", 1)[0] + "/copy.mcap"
    assert location.copy(recording, up) == n and location.size(up) == n
    down = tmp_path / "back" / "copy.mcap"
    assert location.copy(up, down) == n and down.read_bytes() == recording.read_bytes()
    assert location.copy(f"file://{down}", tmp_path / "again.mcap") == n
    assert location.delete(up) and not location.exists(up) and not location.delete(up)
    assert location.delete(down) and not down.exists()


def test_the_cache_keeps_a_local_copy_bounded_by_size(recording, memory_url, tmp_path):
    n = recording.stat().st_size
    cache = location.RecordingCache(tmp_path / "cache", max_bytes=int(1.5 * n))
    assert cache.local(recording) == recording  # a local file is never copied
    first = cache.local(memory_url)
    assert first.parent == tmp_path / "cache" and first.read_bytes() == recording.read_bytes()
    mtime = first.stat().st_mtime_ns
    os.utime(first, ns=(mtime - 10**9, mtime - 10**9))  # read a second ago
    assert cache.local(memory_url) == first  # a hit: the same file, marked recently used
    assert first.stat().st_mtime_ns > mtime - 10**9
    other = memory_url.rsplit("/", 1)[0] + "/other.mcap"
    fsspec.filesystem("memory").pipe(other, recording.read_bytes())
    os.utime(first, ns=(mtime - 10**9, mtime - 10**9))
    second = cache.local(other)
    assert second.is_file() and not first.exists()  # two copies exceed 1.5 recordings: LRU out
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [second.name]
    # a replaced object is fetched again (its size differs)
    fsspec.filesystem("memory").pipe(other, recording.read_bytes()[: n // 2])
    third = cache.local(other)
    assert third != second and third.stat().st_size == n // 2
    with pytest.raises(RecordingError, match="missing"):
        cache.local(memory_url.rsplit("/", 1)[0] + "/none.mcap")
