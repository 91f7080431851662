"""The names of the parameter presets: the one list, importable without the numerics.

:data:`atlasseg.core.runs.params.PRESETS` maps each of these names to the function building its
:class:`~atlasseg.core.runs.params.SegmentParams`; the command line's ``--preset`` choices and the
``preset`` field's choices come from here, so that building the parser (``atlasseg --help``)
imports neither scipy nor the registration modules.
"""

from __future__ import annotations

#: The preset names, in the order ``--help`` and the GUI list them; the first is the default.
PRESET_NAMES: tuple[str, ...] = ("default", "paper", "fast")
DEFAULT_PRESET: str = PRESET_NAMES[0]

__all__ = ["DEFAULT_PRESET", "PRESET_NAMES"]
