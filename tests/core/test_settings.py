"""Shared defaults, named once, overridable from the environment and a TOML file."""

from __future__ import annotations

from pathlib import Path

import pytest

from patchmon.errors import ConfigError
from patchmon.settings import DEFAULTS, Settings, get_settings, load_settings


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("DATA_DIR", "MONITOR_STRIDE", "THREADS", "WORKERS", "WRIST_SIZE", "SETTINGS_FILE"):
        monkeypatch.delenv(f"PATCHMON_{name}", raising=False)
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def test_defaults() -> None:
    s = load_settings()
    assert s == Settings() and s.model_dump() == DEFAULTS.model_dump()
    assert s.monitor_stride == 2 and s.threads >= 1 and s.data_dir == Path("data")


def test_env_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATCHMON_MONITOR_STRIDE", "1")
    monkeypatch.setenv("PATCHMON_DATA_DIR", "/srv/patchmon")
    s = get_settings()
    assert s.monitor_stride == 1 and s.data_dir == Path("/srv/patchmon")
    assert DEFAULTS.monitor_stride == 2  # the built-in defaults do not move


@pytest.mark.parametrize("value", ["0", "-3", "two"])
def test_bad_value_is_a_config_error(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    monkeypatch.setenv("PATCHMON_MONITOR_STRIDE", value)
    with pytest.raises(ConfigError, match=f"monitor_stride.*PATCHMON_MONITOR_STRIDE.*{value}"):
        get_settings()


@pytest.mark.parametrize("value", ["64", "200", "512"])
def test_a_wrist_size_other_than_128_or_256_is_a_config_error(
    monkeypatch: pytest.MonkeyPatch, value: str
) -> None:
    monkeypatch.setenv("PATCHMON_WRIST_SIZE", value)
    with pytest.raises(ConfigError, match=f"wrist_size.*128 or 256.*{value}"):
        get_settings()
    monkeypatch.setenv("PATCHMON_WRIST_SIZE", "128")
    get_settings.cache_clear()
    assert get_settings().wrist_size == 128


def test_file_then_env_then_overrides(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    f = tmp_path / "patchmon.toml"
    f.write_text("[patchmon]\nmonitor_stride = 3\nthreads = 4\nworkers = 5\n")
    monkeypatch.setenv("PATCHMON_SETTINGS_FILE", str(f))
    assert load_settings().monitor_stride == 3
    monkeypatch.setenv("PATCHMON_THREADS", "2")  # the environment beats the file,
    s = load_settings(workers=1)  # explicit values beat both
    assert (s.monitor_stride, s.threads, s.workers) == (3, 2, 1)


def test_bad_settings_file(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("PATCHMON_SETTINGS_FILE", str(tmp_path / "none.toml"))
    with pytest.raises(ConfigError, match="not found"):
        load_settings()
    bad = tmp_path / "bad.toml"
    bad.write_text("monitor_stride = = 2")
    monkeypatch.setenv("PATCHMON_SETTINGS_FILE", str(bad))
    with pytest.raises(ConfigError, match="not readable TOML"):
        load_settings()
    bad.write_text("monitor_stride = 0")
    with pytest.raises(ConfigError, match="monitor_stride"):
        load_settings()


def test_settings_are_frozen() -> None:
    with pytest.raises(ValueError):
        get_settings().threads = 8  # type: ignore[misc]
