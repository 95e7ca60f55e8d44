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
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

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
    wrist_size: int = Field(
        128,
        description="Side the wrist views are encoded at by a monitor built now: 128 (a "
        "quarter of the pixels, the 8×8 latent grid repeated to 16×16) or 256 (the top view's, "
        "the paper's). A checkpoint keeps the size it was trained with.",
    )
    encoder_runtime: Literal["onnx", "torch"] = Field(
        "onnx",
        description="Runtime of the EfficientNet-Lite0 encoder and of F_θ's per-tick call: onnx "
        "(ONNX Runtime: the same features, faster on CPU) or torch (PyTorch, only when asked).",
    )

    @field_validator("wrist_size")
    @classmethod
    def _wrist_size(cls, v: int) -> int:
        if v not in (128, 256):
            raise ValueError(f"must be 128 or 256, got {v}")
        return v

    # the dashboard (backend/api/app.py, backend/data/store.py, backend/api/auth.py)
    database_url: str = Field(
        "",
        description="SQLAlchemy URL of the dashboard's database; empty: "
        "sqlite:///<data_dir>/patchmon.db.",
    )
    session_ttl_s: int = Field(
        12 * 3600, ge=60, description="Lifetime of a dashboard login (seconds)."
    )
    secure_cookies: bool = Field(
        False, description="Send the login cookie only over HTTPS (set behind a TLS proxy)."
    )
    host: str = Field("127.0.0.1", description="Address the dashboard listens on.")
    port: int = Field(8000, ge=1, le=65535, description="Port the dashboard listens on.")
    viser_port: int = Field(
        8081, ge=1, le=65535, description="Loopback port of the viser live view (behind /view/)."
    )

    keep_gb: float = Field(
        20.0,
        ge=0,
        allow_inf_nan=False,
        description="Retention: recordings under data_dir may use this many GB; the oldest "
        "deletable ones go first (0: no size limit).",
    )
    keep_days: float = Field(
        30.0,
        ge=0,
        allow_inf_nan=False,
        description="Retention: deletable recordings older than this many days go (0: no age "
        "limit). Labelled sessions and those with interventions are always kept.",
    )
    min_free_mb: float = Field(
        500.0,
        ge=0,
        allow_inf_nan=False,
        description="Free space (MB) the data_dir's disk must keep: below it retention runs and, "
        "if that is not enough, the live cell holds instead of starting a session.",
    )
    recordings_url: str = Field(
        "",
        description="Where finished recordings go: a folder path or an fsspec URL (s3://bucket/"
        "prefix, ...); each is written under data_dir/sessions, then copied to "
        "<recordings_url>/<cell>/<file> after its session and its row names the copy. Empty: "
        "recordings stay under data_dir/sessions.",
    )
    keep_local_recordings: bool = Field(
        False, description="Keep the local file of a recording copied to recordings_url."
    )
    recordings_cache_gb: float = Field(
        2.0,
        ge=0,
        allow_inf_nan=False,
        description="Local copies of remote recordings that Review reads (data_dir/cache/"
        "recordings) may use this many GB; the least recently read go first.",
    )

    @model_validator(mode="after")
    def _default_database_url(self) -> Settings:
        """An unset ``database_url`` is the SQLite file ``<data_dir>/patchmon.db``."""
        if not self.database_url:
            object.__setattr__(self, "database_url", f"sqlite:///{self.data_dir / 'patchmon.db'}")
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        """Highest first: explicit values, the environment, the TOML settings file."""
        return (init_settings, env_settings, _FileSource(settings_cls))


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


class _FileSource(PydanticBaseSettingsSource):
    """The values of the TOML file named by ``PATCHMON_SETTINGS_FILE`` (a ``[patchmon]`` table
    or top-level keys)."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return None, field_name, False  # unused: __call__ returns the whole table

    def __call__(self) -> dict[str, Any]:
        return _from_file()


def load_settings(**overrides: Any) -> Settings:
    """Settings from (lowest first) the defaults, the TOML file, the environment, ``overrides``.

    An invalid value raises :class:`~patchmon.errors.ConfigError` naming the setting, its
    environment variable and the value given.
    """
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        name = ".".join(str(p) for p in first.get("loc", ())) or "?"
        raise ConfigError(
            f"invalid setting {name} (PATCHMON_{name.upper()} or the settings file): "
            f"{first.get('msg')}, got {first.get('input')!r}"
        ) from None


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (read once)."""
    return load_settings()


DEFAULTS = Settings.model_construct()._default_database_url()
"""The built-in defaults (no environment): dataclass defaults that must not drift (the derived
``database_url`` filled in as validation would)."""


def default_threads() -> int:
    """``PATCHMON_THREADS`` (the built-in default where the environment holds a bad setting:
    the CLI's entry point reports that one)."""
    try:
        return get_settings().threads
    except ConfigError:
        return DEFAULTS.threads


__all__ = ["DEFAULTS", "Settings", "default_threads", "get_settings", "load_settings"]
