"""Structure groups (issue 21, item 5): teeth go with their jaw; the groups file is data,
parsed strictly; the bundled atlas has its groups; no lower teeth on a cranium without mandible."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from atlasseg.core.bundled import default_atlas, resource_path
from atlasseg.core.errors import ConfigError
from atlasseg.core.io import read_mesh
from atlasseg.core.labels.groups import (
    StructureGroup,
    added_by_groups,
    atlas_groups,
    close_absent,
    groups_document,
    groups_sidecar,
    parse_groups,
    read_groups,
)
from atlasseg.core.labels.transfer import AbsentParams, absent_labels
from atlasseg.core.mesh import LabelTable
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.pipeline import segment
from atlasseg.core.runs.validate import default_specs, make_case

TABLE = LabelTable.from_arrays(
    [1, 2, 3, 4, 5], ["mandible", "lower teeth", "left maxilla", "right maxilla", "upper teeth"]
)
LOWER = StructureGroup("lower jaw", (1, 2), (1,))
UPPER = StructureGroup("upper jaw", (3, 4, 5), (3, 4))


def _doc(**group):
    g = {"name": "lower jaw", "labels": ["mandible", "lower teeth"], "absent_with": ["mandible"]}
    g.update(group)
    return {"version": 1, "groups": [g]}


def test_close_absent_takes_the_group_with_its_key():
    assert close_absent([1], [LOWER, UPPER]) == (1, 2)
    assert close_absent([2], [LOWER, UPPER]) == (2,)  # lower teeth alone take nothing
    assert close_absent([3], [LOWER, UPPER]) == (3,)  # one maxilla is not both
    assert close_absent([4, 3], [LOWER, UPPER]) == (3, 4, 5)
    assert close_absent([], [LOWER, UPPER]) == ()
    assert close_absent([1, 9], []) == (1, 9)
    assert added_by_groups([1, 3, 4], [LOWER, UPPER]) == (2, 5)
    # groups chain: a group whose key another group makes absent
    chained = StructureGroup("x", (2, 9), (2,))
    assert close_absent([1], [chained, LOWER]) == (1, 2, 9)


def test_absent_labels_are_closed_under_the_groups():
    coverage = {1: 0.0, 2: 0.4, 3: 1.0, 4: 0.9, 5: 1.2}
    assert absent_labels(coverage, AbsentParams()) == (1,)
    assert absent_labels(coverage, AbsentParams(), [LOWER, UPPER]) == (1, 2)
    assert absent_labels(coverage, AbsentParams(enabled=False), [LOWER]) == ()
    # never everything
    assert absent_labels({1: 0.0, 2: 0.5}, AbsentParams(), [LOWER]) == ()


def test_parse_groups_resolves_names():
    groups = parse_groups(_doc(description="teeth go with the jaw"), TABLE)
    assert groups == (LOWER,)


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"version": 1, "groups": [], "extra": 1}, "unknown key 'extra'"),
        ({"groups": []}, "no 'version'"),
        ({"version": 1}, "no 'groups'"),
        ({"version": 2, "groups": [{}]}, "version must be 1"),
        ({"version": True, "groups": [{}]}, "version must be 1"),
        ({"version": 1, "groups": []}, "non-empty list"),
        ({"version": 1, "groups": {"a": 1}}, "non-empty list"),
        ([1, 2], "must be a JSON object"),
        (_doc(colour="red"), r"groups\[0\]: unknown key 'colour'"),
        ({"version": 1, "groups": [{"name": "x", "labels": ["mandible"]}]}, "no 'absent_with'"),
        (_doc(labels=["mandible", "lower_teeth"]), "the atlas has no label 'lower_teeth'"),
        (_doc(labels=["Mandible", "lower teeth"]), "no label 'Mandible'"),
        (_doc(absent_with=["upper teeth"]), "absent_with must be labels of the group"),
        (_doc(absent_with=[]), "non-empty list of label names"),
        (_doc(labels="mandible"), "non-empty list of label names"),
        (_doc(labels=["mandible", 2]), "non-empty list of label names"),
        (_doc(labels=["mandible", "mandible"]), "twice"),
        (_doc(name=""), "name must be non-empty text"),
        (_doc(name=3), "name must be non-empty text"),
        (_doc(description=["x"]), "description must be text"),
        (
            {"version": 1, "groups": [_doc()["groups"][0], _doc()["groups"][0]]},
            "two groups are named 'lower jaw'",
        ),
    ],
)
def test_parse_groups_is_strict(doc, match):
    with pytest.raises(ConfigError, match=match):
        parse_groups(doc, TABLE)


@pytest.mark.parametrize(
    "text, match",
    [
        ("{not json", "not valid JSON"),
        ('{"version": 1, "version": 1, "groups": []}', "key 'version' appears twice"),
        ('{"version": NaN, "groups": []}', "NaN is not a JSON number"),
        ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
        ("\udcff", "cannot read"),
    ],
)
def test_read_groups_refuses_bad_files(tmp_path, text, match):
    path = tmp_path / "a.groups.json"
    path.write_bytes(text.encode("utf-8", "surrogateescape"))
    with pytest.raises(ConfigError, match=match) as err:
        read_groups(path, TABLE)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_read_groups_missing_and_too_large(tmp_path):
    with pytest.raises(ConfigError, match="no such groups file"):
        read_groups(tmp_path / "none.groups.json", TABLE)
    big = tmp_path / "big.groups.json"
    big.write_text(" " * 1_000_001)
    with pytest.raises(ConfigError, match="more than"):
        read_groups(big, TABLE)


def test_sidecar_beside_the_atlas(tmp_path):
    atlas_path = tmp_path / "my.atlas.vtp"
    assert groups_sidecar(atlas_path) is None
    side = tmp_path / "my.atlas.groups.json"
    side.write_text(json.dumps(_doc()))
    assert groups_sidecar(atlas_path) == side

    class Atlas:
        table = TABLE

    assert atlas_groups(Atlas(), atlas_path) == (LOWER,)
    assert atlas_groups(Atlas(), tmp_path / "other.vtp") == ()
    assert atlas_groups(Atlas(), None, side) == (LOWER,)


def test_the_bundled_atlas_has_its_groups():
    import importlib.util
    import sys

    atlas = read_mesh(default_atlas())
    groups = atlas_groups(atlas, default_atlas())
    ids = {lab.name: lab.id for lab in atlas.table}
    by_name = {g.name: g for g in groups}
    assert by_name["lower jaw"] == StructureGroup(
        "lower jaw", (ids["mandible"], ids["lower teeth"]), (ids["mandible"],)
    )
    assert set(by_name["upper jaw"].labels) == {
        ids["left maxilla"],
        ids["right maxilla"],
        ids["upper teeth"],
    }
    assert set(by_name["upper jaw"].absent_with) == {ids["left maxilla"], ids["right maxilla"]}
    # the file is the build script's output, word for word
    spec = importlib.util.spec_from_file_location(
        "build_resources", resource_path("").parent / "scripts" / "build_resources.py"
    )
    if spec is None or not (resource_path("").parent / "scripts" / "build_resources.py").exists():
        pytest.skip("scripts/ is not installed with the package")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["build_resources"] = mod
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.modules.pop("build_resources", None)
    text = groups_document(mod.GROUPS, "Teeth go with their jaw: written by scripts/build_resources.py")
    assert resource_path("skull_atlas.groups.json").read_text() == text


@pytest.fixture(scope="module")
def mandible_case():
    atlas = read_mesh(default_atlas())
    spec = next(s for s in default_specs(6) if s.missing == "mandible")
    return atlas, make_case(atlas, spec), atlas_groups(atlas, default_atlas())


@pytest.mark.slow
def test_no_lower_teeth_on_validates_missing_mandible_case(mandible_case):
    atlas, case, groups = mandible_case
    lower = next(lab.id for lab in atlas.table if lab.name == "lower teeth")
    result = segment(atlas, case.patient, groups=groups)
    assert int(np.count_nonzero(result.mesh.labels == lower)) == 0
    assert lower in result.absent_labels


@pytest.mark.slow
def test_groups_remove_lower_teeth_the_coverage_keeps(mandible_case):
    """With a coverage threshold low enough that the upper teeth's claims keep the lower
    teeth, only the group takes them away."""
    atlas, case, groups = mandible_case
    lower = next(lab.id for lab in atlas.table if lab.name == "lower teeth")
    p = SegmentParams()
    p = dataclasses.replace(p, transfer=dataclasses.replace(p.transfer, absent=AbsentParams(min_coverage=0.005)))
    without = segment(atlas, case.patient, p)
    with_groups = segment(atlas, case.patient, p, groups=groups)
    assert np.count_nonzero(without.mesh.labels == lower) > 100
    assert np.count_nonzero(with_groups.mesh.labels == lower) == 0
    assert np.mean(with_groups.mesh.labels == case.truth) > np.mean(without.mesh.labels == case.truth)


@pytest.mark.slow
def test_fused_atlases_use_each_atlas_groups(mandible_case):
    from atlasseg.core.runs.fusion import FusionParams, segment_multi
    from atlasseg.core.runs.validate import perturbed_atlases

    atlas, case, groups = mandible_case
    lower = next(lab.id for lab in atlas.table if lab.name == "lower teeth")
    p = SegmentParams()
    p = dataclasses.replace(p, transfer=dataclasses.replace(p.transfer, absent=AbsentParams(min_coverage=0.005)))
    members = [(f"p{i}", m, None) for i, m in enumerate(perturbed_atlases(atlas, 2, seed=5))]
    fusion = FusionParams(workers=1)
    without = segment_multi(members, case.patient, p, fusion)
    fused = segment_multi(members, case.patient, p, fusion, groups={"p0": groups, "p1": groups})
    assert np.count_nonzero(without.mesh.labels == lower) > 0
    assert np.count_nonzero(fused.mesh.labels == lower) == 0
