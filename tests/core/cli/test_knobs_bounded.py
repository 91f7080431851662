"""Every knob bounded (issue 20, items 5 and 8): thread counts, seeds, scan options, config
nesting and constants, coordinates and the Dask scheduler are refused before any work with
one line (no traceback, no hang); a constant volume is not told to try the threshold that
just failed."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest
import SimpleITK as sitk

from atlasseg.core.cli.main import main
from atlasseg.core.io import write_mesh
from atlasseg.core.runs import batch_pool
from atlasseg.core.runs.params import MAX_JSON_DEPTH, SegmentParams, json_depth
from atlasseg.core.threads import available_cores
from tests.helpers import labelled_ball as _ball


@pytest.fixture()
def files(tmp_path):
    write_mesh(_ball(), tmp_path / "atlas.vtp", color_table=True)
    write_mesh(_ball(scale=11.0), tmp_path / "patient.vtp")
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((6, 6, 6), dtype=np.int16)), str(tmp_path / "ct.nii.gz"))
    return tmp_path


def _one_line(capsys, argv, *needles) -> str:
    t0 = time.perf_counter()
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("atlasseg: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert time.perf_counter() - t0 < 30
    return lines[0]


def _segment(d, *extra, patient="patient.vtp"):
    return ["segment", d / "atlas.vtp", d / patient, "-o", d / "out.vtp", "-q", *extra]


def _batch(d, *extra, patient="patient.vtp"):
    """``atlasseg batch`` of ``d``'s atlas and ``patient`` into ``d / "b"``, quiet, with ``extra``."""
    return ["batch", d / "atlas.vtp", d / patient, "-o", d / "b", "-q", *extra]


@pytest.mark.parametrize("threads", ["10000", "0", str(4 * available_cores() + 1)])
def test_threads_at_most_four_per_core(files, capsys, threads):
    _one_line(
        capsys,
        _segment(files, "--threads", threads),
        "--threads must be",
        f"<= {4 * available_cores()}",
    )
    assert not (files / "out.vtp").exists()


@pytest.mark.parametrize("seed", [-1, 2**63])
def test_seed_in_range(files, capsys, seed):
    _one_line(
        capsys,
        _segment(files, "--seed", seed),
        "seed must be a whole number >= 0 and <= 9223372036854775807",
    )
    _one_line(capsys, ["validate", files / "atlas.vtp", "--cases", 1, "--seed", seed], "--seed must be")


@pytest.mark.parametrize(
    "option, value, needle",
    [
        ("--smooth", 100000, "--smooth must be a whole number >= 0 and <= 1000"),
        ("--downsample", 1000, "--downsample must be a whole number >= 1 and <= 32"),
        ("--downsample", 0, "--downsample must be"),
        ("--surface-points", -5, "--surface-points must be"),
        ("--surface-points", 5, "--surface-points must be 0 (never decimate) or >= 1000"),
    ],
)
def test_scan_options_in_range(files, capsys, option, value, needle):
    _one_line(capsys, _segment(files, option, value, patient="ct.nii.gz"), needle)
    _one_line(capsys, _batch(files, option, value, patient="ct.nii.gz"), needle)
    assert not (files / "b").exists() and not (files / "out.vtp").exists()


def test_config_nesting_capped(files, capsys):
    deep = files / "deep.json"
    deep.write_text('{"rigid": ' + "[" * 100_000 + "]" * 100_000 + "}")
    _one_line(
        capsys,
        _segment(files, "--config", deep),
        "deep.json",
        "nested 100001 deep",
        f"at most {MAX_JSON_DEPTH}",
    )
    assert json_depth('{"a": "[[[{{", "b": [[1], {"c": "\\"]"}]}') == 3
    ok = files / "ok.json"
    ok.write_text(json.dumps({"rigid": {"tolerance": 1e-4}}))
    assert SegmentParams.from_json(ok).rigid.tolerance == 1e-4


@pytest.mark.parametrize("constant", ["Infinity", "-Infinity", "NaN"])
def test_config_refuses_nan_and_infinity(files, capsys, constant):
    cfg = files / "inf.json"
    cfg.write_text('{"rigid": {"tolerance": ' + constant + "}}")
    _one_line(capsys, _segment(files, "--config", cfg), "inf.json", constant, "no NaN or Infinity")


def test_huge_coordinates_are_one_line(files, capsys):
    huge = _ball()
    write_mesh(huge.with_points(huge.points * 1e20), files / "huge.vtp")
    _one_line(capsys, _segment(files, patient="huge.vtp"), "huge.vtp")
    _one_line(
        capsys,
        ["segment", files / "huge.vtp", files / "patient.vtp", "-o", files / "o.vtp"],
        "huge.vtp",
    )


def test_scheduler_with_an_unknown_scheme(files, capsys):
    _one_line(capsys, _batch(files, "--scheduler", "garbage://"), "unknown address scheme 'garbage'")
    assert not (files / "b").exists()


def test_scheduler_that_never_answers_times_out(files, capsys, monkeypatch):
    monkeypatch.setattr(batch_pool, "SCHEDULER_TIMEOUT_S", 1.0)
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    accepted = []
    stop = threading.Event()

    def accept():  # accept, then say nothing
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                accepted.append(server.accept()[0])
            except OSError:
                pass

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    try:
        t0 = time.perf_counter()
        address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
        _one_line(capsys, _batch(files, "--scheduler", address), "no answer within 1 s")
        assert time.perf_counter() - t0 < 20  # a hang guard, not a speed test: Dask itself waited past 10 s
    finally:
        stop.set()
        t.join()
        for c in accepted:
            c.close()
        server.close()
    assert accepted and not (files / "b").exists()


def test_a_constant_volume_is_not_told_the_threshold_that_failed(files):
    from atlasseg.core.volumes.reading import read_volume
    from atlasseg.core.volumes.surface import bone_mask, suggest_threshold
    from atlasseg.core.volumes.volume import VolumeError

    vol = read_volume(files / "ct.nii.gz")
    sug, _ = suggest_threshold(vol)
    for threshold in (0.0, sug, 1.0):
        with pytest.raises(VolumeError) as info:
            bone_mask(vol, threshold)
        assert "try --threshold" not in str(info.value)
        assert "no surface at any threshold: every voxel is 0" in str(info.value)


def test_batch_workers_are_bounded(tmp_path, capsys):
    from atlasseg.core.cli.main import main
    from atlasseg.core.threads import MAX_THREADS_PER_CORE, available_cores
    from tests.helpers import RESOURCES

    too_many = MAX_THREADS_PER_CORE * available_cores() + 1
    out = tmp_path / "out"
    assert (
        main(
            [
                "batch",
                "default",
                str(RESOURCES / "sample_patient.vtp"),
                "-o",
                str(out),
                "--workers",
                str(too_many),
                "-q",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--workers must be a whole number" in err[0], err
    assert not out.exists()
