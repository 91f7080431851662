"""A run on a patient with unused vertices (referenced by no face): matched without them,
reported in the input's vertex order.

Unused vertices carry no surface. Matched, they pull the registration and the label vote
towards points that are not there: a mesh in which every vertex has an unused duplicate
lost 6 bones. :func:`atlasseg.core.runs.pipeline.iter_segment` therefore runs on
:func:`atlasseg.core.mesh.without_unused`'s compacted patient and hands the stream to
:func:`on_input_vertices`, which puts every per-vertex result back on the input's vertices
(an unused vertex takes the label and values of its nearest used vertex,
:func:`atlasseg.core.mesh.values_for_all`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Generator
from typing import Protocol

import numpy as np

from atlasseg.core.mesh import LabelledMesh, restore_unused, values_for_all


class _Staged(Protocol):
    """What is read here of a :class:`atlasseg.core.runs.pipeline.StageResult` (the pipeline
    imports this module, not the reverse)."""

    @property
    def stage(self) -> str: ...


def _per_vertex(record, kept: np.ndarray, points: np.ndarray):
    """``record`` (a frozen dataclass) with every (k, ...) array field on the n input vertices."""
    changes = {
        f.name: values_for_all(v, kept, points)
        for f in dataclasses.fields(record)
        if isinstance(v := getattr(record, f.name), np.ndarray) and v.shape[:1] == kept.shape
    }
    return dataclasses.replace(record, **changes) if changes else record


def _stage(stage, kept: np.ndarray, points: np.ndarray):
    """A StageResult whose patient labels are on the input's vertices (built when read)."""
    labels = stage.labels
    mapped = (
        (lambda: values_for_all(np.asarray(labels()), kept, points))
        if callable(labels)
        else values_for_all(labels, kept, points)
    )
    return dataclasses.replace(stage, labels=mapped)


def on_input_vertices(gen: Generator, patient: LabelledMesh, kept: np.ndarray, stage_type: type[_Staged]) -> Generator:
    """``gen``, an :func:`~atlasseg.core.runs.pipeline.iter_segment` on the used vertices
    ``kept`` (k,) of ``patient`` (n vertices), with every ``stage_type`` item (a
    :class:`~atlasseg.core.runs.pipeline.StageResult`) and the returned SegmentResult (mesh,
    stages, transfer, normals) on the n input vertices, and a warning saying how many
    vertices were left out of the matching."""
    points = patient.points
    stages = {}
    while True:
        try:
            item = next(gen)
        except StopIteration as stop:
            result = stop.value
            break
        if isinstance(item, stage_type):
            item = stages[item.stage] = _stage(item, kept, points)
        try:
            yield item
        except GeneratorExit:
            gen.close()
            raise
    n_unused = patient.n_points - len(kept)
    note = (
        f"{n_unused} patient vertices are used by no face: left out of the matching, they take "
        "the label of their nearest used vertex"
    )
    normals = result.patient_normals
    return dataclasses.replace(
        result,
        mesh=restore_unused(patient, result.mesh, kept),
        stages=stages,
        transfer=_per_vertex(result.transfer, kept, points),
        warnings=(note,) + tuple(result.warnings),
        patient_normals=None if normals is None else values_for_all(normals, kept, points),
    )
