"""Parameter fields that carry their documentation (foundation layer: imports nothing).

Every tunable of the registration sections (``rigid``, ``elastic``, ``transfer``) is declared
with :func:`param_field`, so its help text and unit are in :func:`dataclasses.fields` metadata:
the GUI's tooltips, ``params.field_help`` and the docs read them from there.
"""

from __future__ import annotations

from dataclasses import field


def param_field(default, help: str, unit: str = "", **kw):
    """A dataclass field with its help text and unit as metadata (tooltips, --help)."""
    return field(default=default, metadata={"help": help, "unit": unit, **kw})
