"""Parameter fields that carry their documentation, and their range check (foundation layer).

Every tunable of the registration sections (``rigid``, ``elastic``, ``transfer``) is declared
with :func:`param_field`, so its help text and unit are in :func:`dataclasses.fields` metadata:
the GUI's tooltips, ``params.field_help`` and the docs read them from there.
"""

from __future__ import annotations

import math
from dataclasses import field

from atlasseg.core.errors import ConfigError


def param_field(default, help: str, unit: str = "", **kw):
    """A dataclass field with its help text and unit as metadata (tooltips, --help)."""
    return field(default=default, metadata={"help": help, "unit": unit, **kw})


def check_ranges(obj, section: str, rules: dict) -> None:
    """Raise ``ConfigError("<section><key> must be ..., got ...")`` for the first field of
    ``obj`` outside its rule. ``rules``: field name -> (low, high, integer); None bounds are
    open; booleans and non-finite values never pass."""
    for key, (lo, hi, integer) in rules.items():
        value = getattr(obj, key)
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        ok = ok and math.isfinite(value) and (not integer or float(value).is_integer())
        ok = ok and (lo is None or value >= lo) and (hi is None or value <= hi)
        if not ok:
            rule = " and ".join(([f">= {lo}"] if lo is not None else [])
                                + ([f"<= {hi}"] if hi is not None else []))
            raise ConfigError(f"{section}{key} must be {'a whole number ' if integer else ''}{rule}, "
                              f"got {value!r}")
