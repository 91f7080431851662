"""Parameter fields that carry everything about themselves (foundation layer).

Every tunable of every section (``rigid``, ``elastic``, ``transfer``, ``landmarks``, the CT
options) is declared with :func:`param_field`. Its help text, unit, allowed range and choices
live in the field's metadata, and only there: :func:`check_fields` validates a section from
it, the GUI's parameter panel and tooltips, ``params.field_help``, ``--save-config`` and the
docs read it. Class docstrings do not repeat it.
"""

from __future__ import annotations

import math
from dataclasses import field, fields, is_dataclass
from typing import Any

from atlasseg.core.errors import ConfigError

#: metadata keys of a parameter field
META_KEYS = ("help", "unit", "range", "choices")


def param_field(
    default,
    help: str,
    unit: str = "",
    *,
    range: tuple | None = None,
    choices: tuple | None = None,
    **kw,
):
    """A dataclass field with its help text, unit, range and choices as metadata.

    Parameters
    ----------
    default : the default value (a tuple for list-valued fields)
    help : str
        One sentence a user reads in a tooltip or ``--help``.
    unit : str
        What the number counts or measures ("points", "mm", "x median", ...).
    range : (low, high) or None
        Inclusive bounds, None for an open end. Whole numbers are required where the field
        is annotated ``int``; for tuple fields the bounds apply to every element.
    choices : tuple or None
        The allowed values of a choice field.
    """
    meta = {"help": help, "unit": unit, "range": range, "choices": choices, **kw}
    return field(default=default, metadata=meta)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _rule_text(lo, hi, integer: bool) -> str:
    rule = " and ".join(([f">= {lo}"] if lo is not None else []) + ([f"<= {hi}"] if hi is not None else []))
    return f"{'a whole number ' if integer else ''}{rule}".strip()


def check_number(value, name: str, lo=None, hi=None, integer: bool = False) -> None:
    """Raise ``ConfigError("<name> must be ..., got ...")`` unless ``value`` is a finite
    number (not a bool) within [lo, hi], whole where ``integer``."""
    ok = _is_number(value) and math.isfinite(value)
    ok = ok and (not integer or float(value).is_integer())
    ok = ok and (lo is None or value >= lo) and (hi is None or value <= hi)
    if not ok:
        raise ConfigError(f"{name} must be {_rule_text(lo, hi, integer) or 'a finite number'}, got {value!r}")


def _annotation(f) -> str:
    return f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))


def check_fields(obj, section: str) -> None:
    """Check every field of the dataclass ``obj`` against its metadata.

    ``section`` prefixes the key in the message (``"rigid search."`` gives "rigid
    search.coarse_samples must be ..."). Tuple fields (annotation ``tuple[...]``) must be
    non-empty and are normalised to tuples of float or int in place (frozen dataclasses
    too). Fields without range or choices are left alone, and so is None in a field
    annotated ``... | None``.
    """
    for f in fields(obj):
        meta = f.metadata
        lo_hi, choices = meta.get("range"), meta.get("choices")
        value = getattr(obj, f.name)
        name = f"{section}{f.name}"
        if value is None and "None" in _annotation(f):
            continue  # an optional field left empty (``float | None``)
        if choices is not None:
            if value not in choices:
                raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
            continue
        if lo_hi is None:
            continue
        lo, hi = lo_hi
        ann = _annotation(f)
        if ann.startswith("tuple"):
            integer = "int" in ann and "float" not in ann
            vals = tuple(value) if isinstance(value, (list, tuple)) else None
            if not vals or not all(_is_number(v) and math.isfinite(v) for v in vals):
                raise ConfigError(f"{name} must be a non-empty list of numbers, got {value!r}")
            for v in vals:
                try:
                    check_number(v, name, lo, hi, integer=integer)
                except ConfigError:
                    raise ConfigError(
                        f"{name} must be a non-empty list of numbers, each {_rule_text(lo, hi, integer)}, got {value!r}"
                    ) from None
            cast = int if integer else float
            object.__setattr__(obj, f.name, tuple(cast(v) for v in vals))
        else:
            integer = ann == "int"
            check_number(value, name, lo, hi, integer=integer)


def field_meta(cls_or_obj) -> dict[str, dict[str, Any]]:
    """Field name -> its metadata (help, unit, range, choices) of a parameter dataclass."""
    if not is_dataclass(cls_or_obj):
        raise TypeError(f"{cls_or_obj!r} is not a dataclass")
    return {f.name: {k: f.metadata.get(k) for k in META_KEYS} for f in fields(cls_or_obj)}
