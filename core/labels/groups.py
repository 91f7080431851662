"""Structure groups of an atlas: structures that are absent together (teeth go with their jaw).

A group names some labels of the atlas and the labels they hang on: when every label of
``absent_with`` is absent on the patient, so is every label of the group. A cranium without
its mandible has no lower teeth either, even where the upper teeth, which face them, claim
some coverage for them (:func:`atlasseg.core.labels.transfer.label_coverage`).

File format
-----------
``<atlas stem>.groups.json`` beside the atlas (:func:`groups_sidecar`), read with it
(:func:`read_groups`); JSON only, parsed strictly: an unknown key, a wrong type, a duplicate
key or name, or a label name that is not in the atlas's table is a
:class:`~atlasseg.core.errors.ConfigError` naming the file and the place::

    {
      "version": 1,
      "description": "optional text",
      "groups": [
        {"name": "lower jaw", "labels": ["mandible", "lower teeth"], "absent_with": ["mandible"],
         "description": "optional text"}
      ]
    }

``labels`` and ``absent_with`` are label names exactly as in the atlas's table;
``absent_with`` is a non-empty subset of ``labels``.

The rule (:func:`close_absent`) is a pure function: given the absent label ids and the
groups, it returns the absent set closed under the groups (applied until nothing changes,
so groups may chain).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from atlasseg.core.errors import ConfigError
from atlasseg.core.mesh import LabelTable

GROUPS_VERSION = 1
#: The largest groups file read (a few groups take a few hundred bytes).
MAX_BYTES = 1_000_000
_TOP_KEYS = {"version": True, "groups": True, "description": False}  # key: required
_GROUP_KEYS = {"name": True, "labels": True, "absent_with": True, "description": False}


@dataclass(frozen=True)
class StructureGroup:
    """Labels that are absent when their ``absent_with`` labels all are.

    Attributes
    ----------
    name : str
    labels : tuple of int   label ids of the group
    absent_with : tuple of int   label ids (a subset of ``labels``)
    """

    name: str
    labels: tuple[int, ...]
    absent_with: tuple[int, ...]


def close_absent(absent: Iterable[int], groups: Sequence[StructureGroup]) -> tuple[int, ...]:
    """The absent label ids ``absent`` closed under ``groups``, sorted.

    A group whose ``absent_with`` labels are all absent makes all its ``labels`` absent;
    repeated until no group adds a label.
    """
    out = {int(i) for i in absent}
    changed = True
    while changed:
        changed = False
        for g in groups:
            if set(g.absent_with) <= out and not set(g.labels) <= out:
                out |= set(g.labels)
                changed = True
    return tuple(sorted(out))


def added_by_groups(absent: Iterable[int], groups: Sequence[StructureGroup]) -> tuple[int, ...]:
    """The label ids that :func:`close_absent` adds to ``absent``, sorted."""
    before = {int(i) for i in absent}
    return tuple(i for i in close_absent(before, groups) if i not in before)


def groups_sidecar(atlas_path: str | os.PathLike) -> Path | None:
    """``<atlas stem>.groups.json`` beside an atlas file, if it exists."""
    p = Path(atlas_path)
    stem = p.name[: -len(p.suffix)] if p.suffix else p.name
    side = p.with_name(stem + ".groups.json")
    return side if side.is_file() else None


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    keys = [k for k, _ in pairs]
    dup = next((k for k in keys if keys.count(k) > 1), None)
    if dup is not None:
        raise ConfigError(f"key {dup!r} appears twice")
    return dict(pairs)


def _no_constant(name: str):
    raise ConfigError(f"{name} is not a JSON number")


def _keys(obj: Any, allowed: dict[str, bool], where: str) -> dict:
    if not isinstance(obj, dict):
        raise ConfigError(f"{where} must be a JSON object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; use {', '.join(allowed)}")
    lacking = [k for k, required in allowed.items() if required and k not in obj]
    if lacking:
        raise ConfigError(f"{where}: no {lacking[0]!r}")
    if "description" in obj and not isinstance(obj["description"], str):
        raise ConfigError(f"{where}: description must be text")
    return obj


def _names(value: Any, where: str, ids: dict[str, int]) -> tuple[int, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where} must be a non-empty list of label names, got {value!r}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{where} names a label twice")
    unknown = [v for v in value if v not in ids]
    if unknown:
        raise ConfigError(f"{where}: the atlas has no label {unknown[0]!r}")
    return tuple(ids[v] for v in value)


def _group(obj: Any, where: str, ids: dict[str, int]) -> StructureGroup:
    g = _keys(obj, _GROUP_KEYS, where)
    name = g["name"]
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{where}.name must be non-empty text, got {name!r}")
    labels = _names(g["labels"], f"{where}.labels", ids)
    key = _names(g["absent_with"], f"{where}.absent_with", ids)
    if not set(key) <= set(labels):
        raise ConfigError(f"{where}.absent_with must be labels of the group")
    return StructureGroup(name, labels, key)


def parse_groups(data: Any, table: LabelTable, where: str = "groups") -> tuple[StructureGroup, ...]:
    """The groups of a parsed groups document (module docstring) against ``table``.

    Raises
    ------
    ConfigError
        Unknown or missing keys, wrong types or version, duplicate group names, a label
        name not in ``table``; the message starts with ``where``.
    """
    doc = _keys(data, _TOP_KEYS, where)
    if doc["version"] != GROUPS_VERSION or isinstance(doc["version"], bool):
        raise ConfigError(f"{where}: version must be {GROUPS_VERSION}, got {doc['version']!r}")
    if not isinstance(doc["groups"], list) or not doc["groups"]:
        raise ConfigError(f"{where}: groups must be a non-empty list")
    ids = {lab.name: lab.id for lab in table}
    out = tuple(_group(g, f"{where}: groups[{i}]", ids) for i, g in enumerate(doc["groups"]))
    names = [g.name for g in out]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise ConfigError(f"{where}: two groups are named {dup!r}")
    return out


def read_groups(path: str | os.PathLike, table: LabelTable) -> tuple[StructureGroup, ...]:
    """Read a ``.groups.json`` file (JSON only, never code) against the atlas's ``table``.

    Raises
    ------
    ConfigError
        Missing, unreadable, too large or malformed file, or bad content
        (:func:`parse_groups`); one line naming the file.
    """
    path = Path(path)
    try:
        if path.stat().st_size > MAX_BYTES:
            raise ConfigError(f"{path}: more than {MAX_BYTES} bytes; not a groups file")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such groups file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the groups file ({exc})") from None
    try:
        data = json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise ConfigError(f"{path}: not a groups file (JSON nested too deeply)") from None
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return parse_groups(data, table, str(path))


def atlas_groups(atlas, atlas_path=None, groups_path=None) -> tuple[StructureGroup, ...]:
    """The structure groups of an atlas: ``groups_path`` if given, else the
    ``<atlas stem>.groups.json`` beside ``atlas_path`` if there is one, else none.

    Parameters
    ----------
    atlas : LabelledMesh  (its table resolves the names)
    atlas_path, groups_path : path-like or None
    """
    path = groups_path
    if path is None and atlas_path is not None:
        path = groups_sidecar(atlas_path)
    return () if path is None else read_groups(path, atlas.table)


def groups_document(groups: Sequence[tuple[str, Sequence[str], Sequence[str]]], description: str = "") -> str:
    """The JSON text of a groups file: ``groups`` as (name, label names, absent_with names)."""
    doc: dict[str, Any] = {"version": GROUPS_VERSION}
    if description:
        doc["description"] = description
    doc["groups"] = [{"name": n, "labels": list(labels), "absent_with": list(key)} for n, labels, key in groups]
    return json.dumps(doc, indent=2) + "\n"
