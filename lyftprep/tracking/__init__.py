"""lyftprep.tracking: identities per noise setting (dataset ids, synthetic identity switches, a real tracker).

The one stage function is :func:`assign_identities`; :mod:`scoring` scores any identities against the
dataset's. Everything here is pure numpy over :class:`lyftprep.scene.Scene` (no I/O).
"""

from lyftprep.tracking.presets import DEFAULT_PRESET, PRESETS, TrackerPreset
from lyftprep.tracking.settings import (
    Identities,
    NoiseSetting,
    assign_identities,
    study_modes,
    study_noise_settings,
    study_sweep,
)

__all__ = [
    "DEFAULT_PRESET",
    "PRESETS",
    "Identities",
    "NoiseSetting",
    "TrackerPreset",
    "assign_identities",
    "study_modes",
    "study_noise_settings",
    "study_sweep",
]
