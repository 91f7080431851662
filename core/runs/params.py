"""Every pipeline parameter in one frozen dataclass, with strict JSON round trip and presets.

A config file is JSON with the sections ``rigid``, ``elastic`` and ``transfer`` plus the
top-level keys of :class:`SegmentParams`; a section may hold nested sections (such as
``elastic.matching``), each a frozen dataclass. Every key is checked against the
dataclasses at any depth: an unknown key, a wrong type or a value out of range is a
:class:`~atlasseg.core.errors.ConfigError` that names the key (and the file, from
:meth:`SegmentParams.from_json`). Keys left out keep their defaults (or the preset's, when
``"preset"`` is given).

Each field carries ``help`` and ``unit`` in its metadata; :func:`field_help` lists them
for every leaf under its dotted key (GUI tooltips, documentation).
"""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

from atlasseg.core.errors import AtlassegError, ConfigError
from atlasseg.core.fields import check_fields, param_field
from atlasseg.core.labels.transfer import TransferParams
from atlasseg.core.landmarks import LandmarkRefineParams
from atlasseg.core.presets import DEFAULT_PRESET, PRESET_NAMES
from atlasseg.core.registration.elastic import ElasticParams
from atlasseg.core.registration.rigid import RigidParams

#: the largest seed (numpy's generators take 0 .. 2**63 - 1 here)
MAX_SEED = 2**63 - 1
#: the deepest nesting of objects and arrays a JSON parameter file may have
MAX_JSON_DEPTH = 32

SECTIONS = {
    "rigid": RigidParams,
    "elastic": ElasticParams,
    "transfer": TransferParams,
    "landmarks": LandmarkRefineParams,
}


@dataclass(frozen=True)
class SegmentParams:
    """All parameters of ``atlasseg segment``.

    Attributes
    ----------
    rigid, elastic, transfer : the stage parameters (see their classes).
    landmarks : the landmarks' local refinement (``LandmarkRefineParams``; used wherever atlas
        landmarks are transferred: ``segment``, ``batch``, the GUI, ``validate``, fusion).
    elastic_enabled : bool
        False skips the thin-plate spline (rigid + transfer only).
    seed : int
        Seeds every random choice (sampling), so a run is reproducible. It overrides the
        stage seeds.
    preset : str
        The preset these parameters started from (one of
        :data:`~atlasseg.core.presets.PRESET_NAMES`); informative.
    """

    rigid: RigidParams = field(default_factory=RigidParams, metadata={"help": "rigid registration (ICP)", "unit": ""})
    elastic: ElasticParams = field(
        default_factory=ElasticParams,
        metadata={"help": "elastic registration (thin-plate spline)", "unit": ""},
    )
    transfer: TransferParams = field(default_factory=TransferParams, metadata={"help": "label transfer", "unit": ""})
    landmarks: LandmarkRefineParams = field(
        default_factory=LandmarkRefineParams,
        metadata={
            "help": "landmark transfer: the local refinement of each landmark after the warp",
            "unit": "",
        },
    )
    elastic_enabled: bool = field(
        default=True,
        metadata={"help": "false skips the thin-plate spline (rigid + transfer only)", "unit": ""},
    )
    seed: int = param_field(0, "seeds every random choice (overrides the stage seeds)", "", range=(0, MAX_SEED))
    preset: str = field(
        default=DEFAULT_PRESET,
        metadata={
            "help": "the preset these parameters started from",
            "unit": "",
            "choices": PRESET_NAMES,
        },
    )

    def __post_init__(self) -> None:
        check_fields(self, "")

    def seeded(self) -> SegmentParams:
        """Copy whose stage seeds equal ``seed``."""
        rigid = replace(self.rigid, seed=self.seed) if hasattr(self.rigid, "seed") else self.rigid
        elastic = replace(self.elastic, seed=self.seed) if hasattr(self.elastic, "seed") else self.elastic
        return replace(self, rigid=rigid, elastic=elastic)

    # -- JSON ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return _to_jsonable(dataclasses.asdict(self))

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2, sort_keys=False) + "\n"
        if path is not None:
            from atlasseg.core.io import write_text_atomic

            write_text_atomic(path, text)
        return text

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, base: SegmentParams | None = None) -> SegmentParams:
        """Strictly parse ``data`` on top of ``base`` (or its ``preset``, or the defaults)."""
        if not isinstance(data, dict):
            raise ConfigError("config must be a JSON object")
        if base is None:
            preset = data.get("preset", DEFAULT_PRESET)
            base = preset_params(preset)
        return _merge(base, data, "")

    @classmethod
    def from_json(cls, path: str | os.PathLike, *, base: SegmentParams | None = None) -> SegmentParams:
        path = Path(path)
        data = read_json_file(path, "config file")
        try:
            return cls.from_dict(data, base=base)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None

    def config_hash(self) -> str:
        """A short stable hash of the parameters (for resumable batch runs)."""
        import hashlib

        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def read_json_file(path: str | os.PathLike, what: str) -> Any:
    """Parse a JSON file (data only, never code); ConfigError if missing or malformed."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: no such {what}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from None
    depth = json_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise ConfigError(
            f"{path}: objects and arrays nested {depth} deep; a {what} nests at most {MAX_JSON_DEPTH} deep"
        )
    try:
        return json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from None
    except ValueError as exc:  # NaN, Infinity
        raise ConfigError(f"{path}: {exc}") from None


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number a parameter can take (JSON has no NaN or Infinity)")


def json_depth(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` in the JSON ``text`` (brackets inside strings
    do not count), found without parsing, so a file nested 100,000 deep costs no recursion."""
    depth = most = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            most = max(most, depth)
        elif ch in "]}":
            depth -= 1
    return most


def _to_jsonable(obj):
    if isinstance(obj, dict):
        return {k: _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    if hasattr(obj, "item"):
        return obj.item()
    return obj


def _type_ok(value: Any, tp: Any) -> tuple[bool, Any]:  # noqa: C901 - one case per annotation form a config value can take
    """Check ``value`` against the annotation ``tp``; returns (ok, coerced value)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return True, value
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        for arg in args:
            ok, v = _type_ok(value, arg)
            if ok:
                return True, v
        return False, value
    if tp is type(None):
        return value is None, value
    if typing.get_origin(tp) is typing.Literal:
        return value in args, value
    if tp is bool:
        return isinstance(value, bool), value
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool), value
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return True, float(value)
        return False, value
    if tp is str:
        return isinstance(value, str), value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False, value
        if len(args) == 2 and args[1] is Ellipsis:
            items = [_type_ok(v, args[0]) for v in value]
        elif len(args) != len(value):
            return False, value
        else:
            items = [_type_ok(v, a) for v, a in zip(value, args)]
        if all(ok for ok, _ in items):
            return True, tuple(v for _, v in items)
        return False, value
    if isinstance(tp, type):
        return isinstance(value, tp), value
    return True, value


def _merge(obj, data: dict[str, Any], prefix: str):
    """``obj`` (a frozen dataclass) with the values of ``data``, strictly, at any depth.

    A dataclass-valued field takes a JSON object and is merged the same way; every other
    value is type-checked against the annotation. Errors name the dotted key."""
    if not isinstance(data, dict):
        raise ConfigError(f"parameter {prefix.rstrip('.')!r} must be an object of {type(obj).__name__} fields")
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in fields(obj)}
    changes = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"unknown parameter {full!r}; known: {', '.join(sorted(names))}")
        current = getattr(obj, key)
        if is_dataclass(current):
            changes[key] = _merge(current, value, f"{full}.")
            continue
        ok, coerced = _type_ok(value, hints[key])
        if not ok:
            raise ConfigError(f"parameter {full!r} has the wrong type: got {value!r}, expected {hints[key]}")
        changes[key] = coerced
    try:
        return replace(obj, **changes)
    except (ValueError, TypeError, AtlassegError) as exc:
        where = prefix.rstrip(".") or "config"
        raise ConfigError(f"invalid value in {where}: {exc}") from None


def field_help(cls: type, prefix: str = "") -> dict[str, dict[str, Any]]:
    """Every leaf parameter of the dataclass ``cls``, nested sections flattened.

    Returns
    -------
    {dotted key: {"help": str, "unit": str, "type": annotation, "choices": tuple,
    "default": value}}, in field order (``"elastic.matching.samples"``, ...).
    """
    hints = typing.get_type_hints(cls)
    defaults = cls()
    out: dict[str, dict[str, Any]] = {}
    for f in fields(cls):
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if is_dataclass(tp):
            out.update(field_help(tp, f"{key}."))
            continue
        meta = dict(f.metadata)
        out[key] = {
            "help": meta.get("help", ""),
            "unit": meta.get("unit", ""),
            "type": tp,
            "choices": tuple(meta.get("choices") or ()),
            "default": getattr(defaults, f.name),
        }
    return out


def get_param(obj, key: str) -> Any:
    """The value of the dotted ``key`` ("elastic.matching.samples") in ``obj``."""
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def paper_params() -> SegmentParams:
    """The paper's choices: r² log r kernel, every atlas vertex a landmark (as far as the
    memory guard allows), one interpolating-ish round, plain FNN without cleanup."""
    return SegmentParams(
        rigid=RigidParams(),
        elastic=replace(ElasticParams(), kernel="r2logr", n_control=10**9, rounds=1),
        transfer=replace(TransferParams(), k=1, cleanup=False, fill=False),
        preset="paper",
    )


def fast_params() -> SegmentParams:
    return SegmentParams(
        rigid=replace(RigidParams(), n_samples=2000, n_candidates=12),
        elastic=replace(ElasticParams(), n_control=800, rounds=2),
        preset="fast",
    )


_BUILDERS = {"default": SegmentParams, "paper": paper_params, "fast": fast_params}
#: preset name -> function building its parameters, in the order of ``presets.PRESET_NAMES``
#: (a name there without a builder here fails at import).
PRESETS = {name: _BUILDERS[name] for name in PRESET_NAMES}


def preset_params(name: str) -> SegmentParams:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return PRESETS[name]()
