"""The defaults shared across patchmon's packages, named once (pydantic-settings).

Every value can be overridden from the environment (``PATCHMON_<NAME>``, e.g.
``PATCHMON_DATA_DIR=/srv/patchmon``, ``PATCHMON_MONITOR_STRIDE=1``) or from a TOML file named by
``PATCHMON_SETTINGS_FILE``. Modules read them through :func:`get_settings` (cached) or take the
module-level :data:`DEFAULTS` as dataclass defaults; a checkpoint keeps the values it was
trained with, so changing a default never changes a saved monitor. The dashboard extends this
object with its own fields.
"""

from __future__ import annotations

import os
import tomllib
from functools import lru_cache
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from patchmon.errors import ConfigError


class Settings(BaseSettings):
    """patchmon's shared defaults."""

    model_config = SettingsConfigDict(env_prefix="PATCHMON_", extra="ignore", frozen=True)

    data_dir: Path = Field(Path("data"), description="Datasets, recordings, checkpoints.")
    monitor_stride: int = Field(
        2, ge=1, description="The monitor sees every k-th camera frame (2 → 15 Hz at 30 Hz)."
    )
    corridor_stride: int = Field(2, ge=1, description="Chunk rows between corridor samples.")
    blend_steps: int = Field(
        5, ge=0, description="Servo-lag catch-up rows blended from the current state."
    )
    self_motion_horizon: int = Field(
        15, ge=0, description="Chunk rows the self-motion support S_t looks ahead."
    )
    threads: int = Field(
        2, ge=1, description="Torch / ONNX threads per process (1 on a busy machine)."
    )
    workers: int = Field(2, ge=1, description="Worker processes for dataset and benchmark jobs.")


def _from_file() -> dict[str, Any]:
    name = os.environ.get("PATCHMON_SETTINGS_FILE")
    if not name:
        return {}
    path = Path(name)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"settings file {path} (PATCHMON_SETTINGS_FILE) not found") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"settings file {path} is not readable TOML: {exc}") from exc
    return data.get("patchmon", data)


def load_settings(**overrides: Any) -> Settings:
    """Settings from (lowest first) the defaults, the TOML file, the environment, ``overrides``."""
    file_values = _from_file()
    try:
        env = Settings()
        merged = {**file_values, **env.model_dump(exclude_defaults=True), **overrides}
        return Settings(**merged)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        raise ConfigError(f"invalid setting {where}: {first.get('msg')}") from None


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (read once)."""
    return load_settings()


DEFAULTS = Settings.model_construct()
"""The built-in defaults (no environment): dataclass defaults that must not drift."""

__all__ = ["DEFAULTS", "Settings", "get_settings", "load_settings"]
