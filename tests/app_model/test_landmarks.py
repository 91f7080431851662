"""The landmark layer: place, move, rename, delete, undo / redo, the dirty flag, files."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.app.model.landmarks import LandmarkLayer, sidecar_path
from atlasseg.core.errors import AtlassegError
from atlasseg.core.io.markups import LandmarkSet


@pytest.fixture
def layer():
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(3, 3))
    return LandmarkLayer(LandmarkSet(pts, ("nasion", "bregma", "lambda"), ("1", "2", "3"), ("", "", "")))


def test_a_loaded_layer_is_clean(layer):
    assert len(layer) == 3 and not layer.dirty and not layer.can_undo


def test_place_then_undo_and_redo(layer):
    heard = []
    layer.listeners.append(heard.append)
    i = layer.add([1.0, 2.0, 3.0])
    assert i == 3 and layer.labels[i] == "L4"
    np.testing.assert_array_equal(layer.points[i], [1.0, 2.0, 3.0])
    assert layer.dirty and layer.undo_name == "Place landmark 'L4'"
    assert layer.undo() == "Place landmark 'L4'"
    assert len(layer) == 3 and not layer.dirty
    assert layer.redo_name == "Place landmark 'L4'"
    layer.redo()
    assert layer.labels == ["nasion", "bregma", "lambda", "L4"]
    assert heard == ["edit", "undo", "redo"]


def test_next_label_skips_names_in_use(layer):
    layer.rename(0, "L4")
    assert layer.next_label() == "L5"


def test_a_drag_is_one_step(layer):
    start = layer.points[1].copy()
    layer.begin_move(1)
    for x in (0.1, 0.2, 0.3):
        layer.move_to(1, start + x)
    assert len(layer._undo) == 0  # no step while dragging
    step = layer.end_move()
    assert step is not None and step.name == "Move landmark 'bregma'"
    np.testing.assert_allclose(layer.points[1], start + 0.3)
    layer.undo()
    np.testing.assert_array_equal(layer.points[1], start)
    assert not layer.dirty


def test_a_drag_back_to_the_start_records_nothing(layer):
    start = layer.points[0].copy()
    layer.begin_move(0)
    layer.move_to(0, start + 1)
    layer.move_to(0, start)
    assert layer.end_move() is None and not layer.can_undo
    assert layer.end_move() is None  # no drag in progress


def test_rename_and_delete_undo(layer):
    assert not layer.rename(0, "  ")  # blank: refused
    assert not layer.rename(0, "nasion")  # unchanged: no step
    assert layer.rename(0, " N ")
    assert layer.labels[0] == "N" and layer.undo_name == "Rename landmark 'nasion' to 'N'"
    pts = layer.points.copy()
    layer.delete(1)
    assert layer.labels == ["N", "lambda"] and layer.ids == ["1", "3"]
    np.testing.assert_array_equal(layer.points, pts[[0, 2]])
    layer.undo()
    layer.undo()
    assert layer.labels == ["nasion", "bregma", "lambda"] and not layer.dirty
    np.testing.assert_array_equal(layer.points, pts)


def test_save_clears_the_dirty_flag_and_round_trips(layer, tmp_path):
    layer.add([0.5, 0.5, 0.5], "tip")
    with pytest.raises(AtlassegError, match="no landmark file"):
        layer.save()
    out = layer.save(tmp_path / "atlas.mrk.json")
    assert out == tmp_path / "atlas.mrk.json" and layer.path == out and not layer.dirty
    back = LandmarkLayer.load(out)
    assert back.labels == layer.labels and back.coordinate_system == layer.coordinate_system
    np.testing.assert_allclose(back.points, layer.points, atol=1e-6)
    layer.undo()  # the place is still undoable after saving; the layer is dirty again
    assert layer.dirty


def test_sidecar_path_is_beside_the_mesh():
    assert sidecar_path("/data/skull_atlas.vtp").as_posix() == "/data/skull_atlas.mrk.json"
    assert sidecar_path("noext").name == "noext.mrk.json"
