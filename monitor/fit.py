"""Deprecated: fit PATCH with :func:`monitor.patch.fit_patch` (settings in
:class:`monitor.training.TrainingConfig`); F_θ's presets are
:data:`monitor.training.DYNAMICS_PRESETS`. Kept while ``patchmon train`` imports them from here."""

from monitor.training import DYNAMICS_PRESETS

__all__ = ["DYNAMICS_PRESETS"]
