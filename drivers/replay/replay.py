"""ReplayCell: an MCAP recording played back as a cell, frame by frame.

``read()`` returns the recorded observation of the current frame (cameras and arms exactly as
recorded); the recorded policy contexts, ground truth and extras of the same frame come through
their own calls (:meth:`ReplayCell.policy_contexts`, :meth:`ReplayCell.truth`,
:meth:`ReplayCell.extras`), never inside the observation. ``send()`` lets one control period
pass, i.e. advances to the next recorded frame. **Commands are ignored**: a recording cannot be
steered, so the arms go where they went when it was recorded (actions are still validated like
on every driver, so a caller's bad command is caught here too).

End of the recording: after ``send()`` past the last frame, :attr:`ReplayCell.exhausted` is
True and ``read()`` raises :class:`ReplayExhaustedError`. A damaged (truncated, corrupt)
recording plays its intact frames, then ``read()`` raises :class:`ReplayError` naming the file,
the byte offset and the number of intact frames (the reader's
:class:`~patchmon.recording.RecordingError` is chained). A new ``connect()`` replays from the
start.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

from drivers.base import Cell, Observation, register_driver
from drivers.replay.config_replay import ReplayConfig
from patchmon.cell import CellConfig
from patchmon.contracts import FloatArray, Frame, FrameTruth, PolicyContext
from patchmon.errors import DriverError
from patchmon.recording import RecordedFrame, RecordingError, RecordingReader


class ReplayError(DriverError):
    """The recording cannot be (further) replayed: missing, not a recording, or damaged."""


class ReplayExhaustedError(ReplayError):
    """Every frame of the recording has been replayed."""


@register_driver("replay", ReplayConfig)
class ReplayCell(Cell):
    """Plays a recording as a cell (see the module docstring)."""

    config: ReplayConfig

    def __init__(self, config: ReplayConfig) -> None:
        super().__init__(config)
        self.cell: CellConfig | None = None
        """The recorded cell's configuration (known once connected)."""
        self.meta: dict = {}
        """The recording's episode metadata (known once connected)."""
        self._reader: RecordingReader | None = None
        self._frames: Iterator[RecordedFrame] | None = None
        self._current: RecordedFrame | None = None
        self._exhausted = False
        self._damage: RecordingError | None = None
        self._replayed = 0

    # ------------------------------------------------------------------ device
    def _connect(self) -> None:
        try:
            reader = RecordingReader(self.config.path)
        except RecordingError as exc:
            raise ReplayError(f"replay driver: {exc}") from exc
        self._reader = reader
        self.cell, self.meta = reader.cell, reader.meta
        self._frames = reader.frames(strict=True)
        self._current, self._exhausted, self._damage, self._replayed = None, False, None, 0

    def _read(self) -> Observation:
        f = self._recorded().frame
        return Observation(seq=f.seq, t=f.t, top=f.top, wrist=f.wrist, arms=f.arms)

    def _send(self, actions: dict[str, FloatArray]) -> None:
        """Advance to the next recorded frame; ``actions`` are ignored (see the module doc)."""
        self._recorded()  # the current frame passes, read or not
        self._current = None
        self._fetch()

    def _disconnect(self) -> None:
        if self._frames is not None and hasattr(self._frames, "close"):
            self._frames.close()  # closes the file
        self._frames, self._current = None, None

    # ------------------------------------------------------------------ the recording
    @property
    def exhausted(self) -> bool:
        """True once no frame is left to read (the end, or damage: see :attr:`error`)."""
        self.require_connected("exhausted")
        self._fetch()
        return self._exhausted

    @property
    def error(self) -> RecordingError | None:
        """The damage the reader found, once replay reached it."""
        return self._damage

    @property
    def n_frames(self) -> int:
        """Intact frames in the recording."""
        self.require_connected("n_frames")
        assert self._reader is not None
        return self._reader.n_frames

    @property
    def frames_replayed(self) -> int:
        """Frames read from the recording so far (the current one included)."""
        return self._replayed

    def policy_contexts(self) -> dict[str, PolicyContext]:
        """The recorded policy context of each arm at the current frame."""
        self.require_connected("policy_contexts()")
        return dict(self._recorded().frame.policy)

    def truth(self, contexts: Mapping[str, PolicyContext] | None = None) -> FrameTruth | None:
        """The recorded ground truth of the current frame (None if the recording has none).
        ``contexts`` is ignored: the truth was computed when the frame was recorded."""
        self.require_connected("truth()")
        return self._recorded().truth

    def extras(self) -> dict[str, dict]:
        """The recorded extra messages of the current frame, by topic."""
        self.require_connected("extras()")
        return dict(self._recorded().extras)

    def frame(self) -> Frame:
        """The recorded frame (observation and policy contexts; no ground truth)."""
        self.require_connected("frame()")
        return self._recorded().frame

    # ------------------------------------------------------------------ internals
    def _fetch(self) -> None:
        if self._current is not None or self._exhausted:
            return
        assert self._frames is not None
        try:
            self._current = next(self._frames)
            self._replayed += 1
        except StopIteration:
            self._exhausted = True
        except RecordingError as exc:
            self._damage = exc
            self._exhausted = True

    def _recorded(self) -> RecordedFrame:
        self._fetch()
        if self._current is not None:
            return self._current
        path = self.config.path
        if self._damage is not None:
            raise ReplayError(
                f"replay of {path} stopped after {self._replayed} intact frame(s): {self._damage}"
            ) from self._damage
        raise ReplayExhaustedError(
            f"the recording {path} has no more frames: all {self._replayed} were replayed; "
            "check `exhausted` before read(), or disconnect() and connect() to replay it again"
        )


class RecordedPolicy:
    """The recorded policy of one arm, played back beside a :class:`ReplayCell`.

    ``step()`` returns the recorded context of the cell's current frame (a recording cannot be
    steered: pausing marks the context paused for the monitor and the router, but the recorded
    arm moves on). ``done`` once the recording is exhausted. Used by ``patchmon serve --driver
    replay`` to watch a recorded session through the live monitor, router and view."""

    def __init__(self, cell: ReplayCell, arm: str) -> None:
        self.cell, self.arm = cell, arm
        self._paused = False
        self._last: PolicyContext | None = None
        self.policy_id = ""

    def reset(self, state) -> None:
        self._paused, self._last = False, None

    def step(self, state) -> PolicyContext:
        ctx = self.cell.policy_contexts()[self.arm]
        self.policy_id = ctx.policy_id
        self._last = ctx
        return ctx

    def pause(self) -> None:
        self._paused = True

    def resume(self, state) -> None:
        self._paused = False

    def context(self) -> PolicyContext:
        ctx = self.step(None)
        return PolicyContext(ctx.policy_id, ctx.chunk, ctx.chunk_step, ctx.samples, paused=True)

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def done(self) -> bool:
        return self.cell.exhausted


__all__ = [
    "RecordedPolicy",
    "ReplayCell",
    "ReplayConfig",
    "ReplayError",
    "ReplayExhaustedError",
]
