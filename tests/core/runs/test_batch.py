"""``atlasseg batch``: parallel = serial, resume after SIGKILL, failures, fail-fast, Dask.

Small cohort: the ~6k-vertex atlas and 4 synthetic patients of 3000 vertices with a fast
configuration (well under a second per case), so the whole file stays quick.
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from atlasseg.core.cli import main
from atlasseg.core.cli.batch import BatchProgress
from atlasseg.core.errors import AtlassegError
from atlasseg.core.io import read_mesh, write_mesh
from atlasseg.core.runs.batch import (
    CaseOutcome,
    default_workers,
    done_report,
    fingerprint,
    plan_cases,
    run_batch,
)
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.validate import CaseSpec, make_case
from tests.helpers import ROOT

FAST = {
    "preset": "fast",
    "elastic": {"n_control": 300, "rounds": 1},
    "rigid": {"n_samples": 1000, "n_candidates": 4},
}
N_CASES = 4


@pytest.fixture(scope="module")
def cohort(small_atlas, tmp_path_factory):
    """atlas.vtp, p0..p3 (.ply and .vtp), a truncated bad.stl and the fast config."""
    d = tmp_path_factory.mktemp("cohort")
    write_mesh(small_atlas, d / "atlas.vtp")
    patients = []
    for i in range(N_CASES):
        case = make_case(small_atlas, CaseSpec(seed=i, patient_points=3000))
        path = d / (f"p{i}.ply" if i % 2 else f"p{i}.vtp")
        write_mesh(case.patient, path)
        patients.append(path)
    bad = d / "bad.stl"
    bad.write_bytes(b"solid broken\n  facet normal 0 0 1\n    outer loop\n")
    cfg = d / "fast.json"
    cfg.write_text(json.dumps(FAST))
    return {
        "dir": d,
        "atlas": d / "atlas.vtp",
        "patients": patients,
        "bad": bad,
        "config": cfg,
        "params": SegmentParams.from_json(cfg),
    }


def batch_args(cohort, patients, out, *extra) -> list[str]:
    """``atlasseg batch`` of the cohort's atlas and ``patients`` into ``out`` with the fast
    config, then ``extra``."""
    return [
        "batch",
        str(cohort["atlas"]),
        *map(str, patients),
        "-o",
        str(out),
        "--config",
        str(cohort["config"]),
        *extra,
    ]


def read_summary(outdir: Path) -> dict[str, dict]:
    with open(outdir / "summary.csv", newline="", encoding="utf-8") as fh:
        return {row["name"]: row for row in csv.DictReader(fh)}


def assert_valid_outputs(outdir: Path, names, n_labels: int) -> None:
    for name in names:
        mesh = read_mesh(outdir / f"{name}.vtp", require_labels=True)
        assert mesh.labels.min() >= 0 and len(mesh.table) == n_labels
        assert {"confidence", "distance"} <= set(mesh.point_data)
        report = json.loads((outdir / f"{name}.report.json").read_text())
        assert report["status"] == "ok"
    assert not [p.name for p in outdir.iterdir() if ".tmp" in p.name or p.name.endswith(".probe")]


@pytest.fixture(scope="module")
def serial_run(cohort, tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    return out, run_batch(cohort["atlas"], cohort["patients"], out, cohort["params"], workers=1)


@pytest.mark.slow
def test_parallel_identical_to_serial(cohort, serial_run, tmp_path):
    out1, res1 = serial_run
    res2 = run_batch(cohort["atlas"], cohort["patients"], tmp_path, cohort["params"], workers=2, montage=False)
    assert res1.engine == "serial" and res2.engine == "processes" and res2.workers == 2
    assert [o.status for o in res1.outcomes] == [o.status for o in res2.outcomes] == ["ok"] * N_CASES
    pids = set()
    for o1, o2 in zip(res1.outcomes, res2.outcomes):
        a = read_mesh(out1 / f"{o1.name}.vtp")
        b = read_mesh(tmp_path / f"{o2.name}.vtp")
        np.testing.assert_array_equal(a.labels, b.labels)
        # float32 confidences may differ in the last bit: workers run with fewer BLAS threads
        np.testing.assert_allclose(a.point_data["confidence"], b.point_data["confidence"], atol=1e-5)
        np.testing.assert_array_equal(a.point_data["distance"], b.point_data["distance"])
        assert o1.report["rigid"] == o2.report["rigid"] and o1.report["labels"] == o2.report["labels"]
        assert o2.report["started_utc"] < o2.report["finished_utc"]
        worker = o2.report["worker"]
        if worker["pid"] != os.getpid():  # a spawned worker: it loaded the atlas once
            assert worker["atlas_loads"] == 1
        assert worker["threads"] == max(1, default_workers() // 2)  # cores // workers on every lane
        pids.add(worker["pid"])
    # one lane is this process (it starts at once), the other a spawned worker; each takes a
    # case at the start
    assert os.getpid() in pids and len(pids) == 2
    assert_valid_outputs(tmp_path, [o.name for o in res2.outcomes], len(read_mesh(cohort["atlas"]).table))


@pytest.mark.slow
def test_same_contract_as_segment(cohort, serial_run, tmp_path):
    out, _ = serial_run
    patient = cohort["patients"][0]
    rc = main(
        [
            "segment",
            str(cohort["atlas"]),
            str(patient),
            "-o",
            str(tmp_path / "seg.vtp"),
            "--report",
            str(tmp_path / "seg.json"),
            "--config",
            str(cohort["config"]),
            "-q",
        ]
    )
    assert rc == 0
    seg = read_mesh(tmp_path / "seg.vtp")
    bat = read_mesh(out / f"{patient.stem}.vtp")
    np.testing.assert_array_equal(seg.labels, bat.labels)
    assert set(seg.point_data) == set(bat.point_data)
    assert [(lab.id, lab.name, lab.color) for lab in seg.table] == [(lab.id, lab.name, lab.color) for lab in bat.table]
    assert (out / f"{patient.stem}.ctbl").exists()
    seg_report = json.loads((tmp_path / "seg.json").read_text())
    bat_report = json.loads((out / f"{patient.stem}.report.json").read_text())
    assert set(seg_report) <= set(bat_report)
    assert {"status", "inputs", "worker"} <= set(bat_report) - set(seg_report)
    for key in ("config_hash", "params", "labels", "rigid", "patient", "unlabelled_vertices"):
        assert seg_report[key] == bat_report[key], key


@pytest.mark.slow
def test_summary_and_montage(cohort, serial_run):
    out, res = serial_run
    rows = read_summary(out)
    assert list(rows) == [p.stem for p in cohort["patients"]]
    atlas = read_mesh(cohort["atlas"])
    for row, outcome in zip(rows.values(), res.outcomes):
        assert row["status"] == "ok" and row["error"] == ""
        for stage in ("input", "rigid", "elastic", "labels", "total"):
            assert float(row[f"time_{stage}_s"]) >= 0
        assert float(row["icp_rms"]) > 0 and 0.5 < float(row["icp_scale"]) < 2
        counts = {lab.id: int(row[f"n_{lab.name}"]) for lab in atlas.table}
        report_counts = {d["id"]: d["vertices"] for d in outcome.report["labels"]}
        assert {k: v for k, v in counts.items() if v} == {k: v for k, v in report_counts.items() if k}
        assert sum(counts.values()) + int(row["unlabelled"]) == outcome.report["patient"]["points"]


@pytest.mark.slow
def test_montage_pixels(serial_run):
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    out, _ = serial_run
    reader = vtk.vtkPNGReader()
    reader.SetFileName(str(out / "montage.png"))
    reader.Update()
    w, h, _ = reader.GetOutput().GetDimensions()
    rgb = vtk_to_numpy(reader.GetOutput().GetPointData().GetScalars()).reshape(h, w, -1)[::-1, :, :3]
    assert (w, h) == (2 * 260, 2 * 220)
    for r in range(2):
        for c in range(2):
            tile = rgb[r * 220 : (r + 1) * 220, c * 260 : (c + 1) * 260].astype(int)
            colourful = (tile.max(axis=2) - tile.min(axis=2)) > 40
            assert colourful.mean() > 0.02, (r, c)


@pytest.mark.slow
def test_bad_file_recorded_and_others_finish(cohort, tmp_path, capsys):
    patients = [*cohort["patients"][:2], cohort["bad"]]
    rc = main(batch_args(cohort, patients, tmp_path, "--workers", "1", "--no-montage"))
    assert rc == 1
    rows = read_summary(tmp_path)
    assert rows["bad"]["status"] == "failed"
    assert "bad.stl" in rows["bad"]["error"] and "\n" not in rows["bad"]["error"]
    assert [rows[p.stem]["status"] for p in cohort["patients"][:2]] == ["ok", "ok"]
    assert not (tmp_path / "bad.vtp").exists()
    assert json.loads((tmp_path / "bad.report.json").read_text())["status"] == "failed"
    err = capsys.readouterr().err
    assert "1 failed" in err and "remaining" in err and "ETA" in err
    assert "Traceback" not in err
    assert f"atlasseg: error: bad: {rows['bad']['error']}" in err


@pytest.mark.slow
def test_fail_fast_stops_early(cohort, tmp_path):
    patients = [cohort["bad"], *cohort["patients"][:2]]
    rc = main(batch_args(cohort, patients, tmp_path, "--workers", "1", "--fail-fast", "--no-montage", "-q"))
    assert rc == 1
    rows = read_summary(tmp_path)
    assert rows["bad"]["status"] == "failed"
    for p in cohort["patients"][:2]:
        assert rows[p.stem]["status"] == "skipped" and "fail-fast" in rows[p.stem]["error"]
        assert not (tmp_path / f"{p.stem}.vtp").exists()


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "atlasseg", *map(str, args)]


def _start_and_wait_for_first_report(args, out: Path) -> subprocess.Popen:
    env = dict(os.environ, PYVISTA_OFF_SCREEN="true")
    proc = subprocess.Popen(_cli(*args), cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not list(out.glob("*.report.json")):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no case finished: {proc.communicate()[1].decode()}")
        time.sleep(0.02)
    return proc


@pytest.mark.slow
def test_ctrl_c_keeps_finished_cases(cohort, tmp_path):
    out = tmp_path / "out"
    args = batch_args(cohort, cohort["patients"], out, "--workers", "2", "--no-montage")
    proc = _start_and_wait_for_first_report(args, out)
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:  # hung: do not leave it behind
            proc.kill()
            proc.communicate()
    err = err.decode()
    if proc.returncode == 0:  # the cohort finished before the signal arrived
        return
    assert proc.returncode == 130, err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    rows = read_summary(out)
    done = [n for n, r in rows.items() if r["status"] == "ok"]
    assert done and all(r["error"] == "not run: interrupted" for r in rows.values() if r["status"] == "skipped")
    assert_valid_outputs(out, done, len(read_mesh(cohort["atlas"]).table))


@pytest.mark.slow
def test_resume_after_sigkill(cohort, tmp_path):
    out = tmp_path / "out"
    args = batch_args(cohort, cohort["patients"], out, "--workers", "2", "--no-montage")
    proc = _start_and_wait_for_first_report(args, out)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL

    # the workers die with their parent: once they are gone nothing more gets written (a loaded
    # machine may take a while to reap them, so wait until the folder stops changing)
    def reports():
        return {p.name: p.stat().st_mtime_ns for p in out.glob("*.report.json")}

    finished = reports()
    for _ in range(30):
        time.sleep(1.0)
        now = reports()
        if now == finished:
            break
        finished = now
    assert finished and len(finished) < N_CASES
    time.sleep(1.0)
    assert reports() == finished
    assert not (out / "summary.csv").exists()

    env = dict(os.environ, PYVISTA_OFF_SCREEN="true")
    res = subprocess.run(
        _cli(*args, "--resume", "--workers", "1"),
        check=False,
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert res.returncode == 0, res.stderr
    rows = read_summary(out)
    for name, mtime in finished.items():
        stem = name[: -len(".report.json")]
        assert (out / name).stat().st_mtime_ns == mtime, (name, rows, res.stderr)  # not run again
        assert rows[stem]["status"] == "skipped" and rows[stem]["error"] == ""
    ran = [n for n, r in rows.items() if r["status"] == "ok"]
    assert len(ran) == N_CASES - len(finished)
    assert_valid_outputs(out, rows, len(read_mesh(cohort["atlas"]).table))
    # the reports of one cohort all agree on the configuration
    hashes = {json.loads((out / f"{n}.report.json").read_text())["config_hash"] for n in rows}
    assert hashes == {cohort["params"].config_hash()}


@pytest.mark.slow
def test_resume_reruns_changed_inputs_or_config(cohort, serial_run, tmp_path):
    out, _ = serial_run
    params = cohort["params"]
    atlas_fp = fingerprint(cohort["atlas"])
    cases = plan_cases(cohort["patients"], out)
    assert all(done_report(c, params.config_hash(), atlas_fp) for c in cases)
    other = SegmentParams.from_dict({**FAST, "seed": 7})
    assert not any(done_report(c, other.config_hash(), atlas_fp) for c in cases)
    moved = dict(atlas_fp, mtime_ns=atlas_fp["mtime_ns"] + 1)
    assert not any(done_report(c, params.config_hash(), moved) for c in cases)
    # a touched patient is run again, the others are not
    copy = tmp_path / "copy"
    copy.mkdir()
    for c in cases:
        for suffix in (".vtp", ".report.json", ".ctbl"):
            (copy / f"{c.name}{suffix}").write_bytes((out / f"{c.name}{suffix}").read_bytes())
    st = cases[1].patient.stat()
    os.utime(cases[1].patient, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    try:
        res = run_batch(cohort["atlas"], cohort["patients"], copy, params, workers=1, resume=True, montage=False)
    finally:
        os.utime(cases[1].patient, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert [o.status for o in res.outcomes] == ["skipped", "ok", "skipped", "skipped"]


@pytest.mark.slow
def test_dask_scheduler(cohort, serial_run, tmp_path):
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    out1, _ = serial_run
    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,
        host="127.0.0.1",
        protocol="tcp",
        dashboard_address=None,
    ) as cluster:
        patients = [*cohort["patients"][:2], cohort["bad"]]
        rc = main(
            batch_args(cohort, patients, tmp_path, "--scheduler", cluster.scheduler_address, "--no-montage", "-q")
        )
    assert rc == 1
    rows = read_summary(tmp_path)
    assert [rows[p.stem]["status"] for p in cohort["patients"][:2]] == ["ok", "ok"]
    assert rows["bad"]["status"] == "failed" and "bad.stl" in rows["bad"]["error"]
    loads = []
    for p in cohort["patients"][:2]:
        np.testing.assert_array_equal(
            read_mesh(tmp_path / f"{p.stem}.vtp").labels, read_mesh(out1 / f"{p.stem}.vtp").labels
        )
        loads.append(json.loads((tmp_path / f"{p.stem}.report.json").read_text())["worker"]["atlas_loads"])
    # the in-process worker read the atlas once for both cases (the counter is the
    # process's: earlier tests in this process may have loaded other atlases)
    assert loads[0] == loads[1] >= 1


def test_dask_missing_is_one_line_error(cohort, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)
    rc = main(
        [
            "batch",
            str(cohort["atlas"]),
            str(cohort["patients"][0]),
            "-o",
            str(tmp_path),
            "--scheduler",
            "tcp://127.0.0.1:1",
            "-q",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("atlasseg: error: ") and "atlasseg[cluster]" in err[0]


@pytest.mark.parametrize("what", ["duplicate-stem", "no-match", "bad-atlas", "zero-workers"])
def test_usage_errors(cohort, tmp_path, capsys, what):
    atlas, patients = str(cohort["atlas"]), [str(cohort["patients"][0])]
    extra: list[str] = []
    if what == "duplicate-stem":
        other = tmp_path / "elsewhere"
        other.mkdir()
        dup = other / cohort["patients"][0].name
        dup.write_bytes(cohort["patients"][0].read_bytes())
        patients.append(str(dup))
    elif what == "no-match":
        patients = [str(tmp_path / "nothing*.stl")]
    elif what == "bad-atlas":
        atlas = str(cohort["patients"][1])  # a patient has no labels
    else:
        extra = ["--workers", "0"]
    rc = main(["batch", atlas, *patients, "-o", str(tmp_path / "out"), "-q", *extra])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("atlasseg: error: "), err


def test_progress_line():
    buf = io.StringIO()
    progress = BatchProgress(5, skipped=1, stream=buf)
    progress.start()
    progress(CaseOutcome("a", "ok", seconds=1.0))
    progress(CaseOutcome("b", "failed", "b.stl: file is empty"))
    lines = buf.getvalue().splitlines()
    assert lines[0] == "batch: 4 cases to run, 1 already done"
    assert lines[-1].startswith("batch: 2/5 done, 1 failed, 2 remaining, ETA ")
    assert "b: failed (b.stl: file is empty)" in lines[-1]


def test_plan_cases_refuses_outputs_as_inputs(tmp_path):
    (tmp_path / "p.vtp").write_bytes(b"x")
    with pytest.raises(AtlassegError, match="output of this batch"):
        plan_cases([tmp_path / "p.vtp"], tmp_path)
    assert [c.name for c in plan_cases([tmp_path / "p.vtp", tmp_path / "p.vtp"], tmp_path / "o")] == ["p"]


def test_largest_cases_are_started_first(tmp_path):
    # the pool gets the cases longest first (by input size), ties and unreadable inputs
    # in their given order, the unreadable ones last
    from atlasseg.core.runs.batch import Case, largest_first

    cases = []
    for name, size in (("a", 10), ("b", 300), ("c", 10), ("d", 50)):
        path = tmp_path / f"{name}.ply"
        path.write_bytes(b"x" * size)
        cases.append(Case(name, path, tmp_path / f"{name}.vtp", tmp_path / f"{name}.json"))
    dicom = tmp_path / "e"
    dicom.mkdir()
    for i in range(3):
        (dicom / f"{i}.dcm").write_bytes(b"x" * 40)
    cases.append(Case("e", dicom, tmp_path / "e.vtp", tmp_path / "e.json"))
    cases.append(Case("gone", tmp_path / "gone.ply", tmp_path / "g.vtp", tmp_path / "g.json"))
    assert [c.name for c in largest_first(cases)] == ["b", "e", "d", "a", "c", "gone"]


class _BrokenPool:
    """A process pool whose workers died: every submit raises, as ProcessPoolExecutor's."""

    _processes = None

    def submit(self, *args, **kwargs):
        from concurrent.futures.process import BrokenProcessPool

        raise BrokenProcessPool("A child process terminated abruptly")

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def test_a_broken_worker_pool_fails_its_cases_not_the_batch(cohort, tmp_path, monkeypatch):
    """With 2 lanes, the cases handed to a broken pool are failed with a one-line reason and
    the lane in this process finishes the others."""
    import atlasseg.core.runs.batch as batch

    monkeypatch.setattr(batch, "_start_pool", lambda atlas_path, workers: _BrokenPool())
    res = run_batch(cohort["atlas"], cohort["patients"], tmp_path, cohort["params"], workers=2, montage=False)
    statuses = {o.name: o.status for o in res.outcomes}
    failed = [o for o in res.outcomes if o.status == "failed"]
    assert res.engine == "processes" and set(statuses.values()) == {"ok", "failed"}
    assert all(o.error.startswith("worker failed: ") and "terminated abruptly" in o.error for o in failed)
    assert "\n" not in "".join(o.error for o in failed)
    ok = [n for n, s in statuses.items() if s == "ok"]
    assert ok and all(o.report["worker"]["pid"] == os.getpid() for o in res.outcomes if o.status == "ok")
    assert_valid_outputs(tmp_path, ok, len(read_mesh(cohort["atlas"]).table))
    assert read_summary(tmp_path).keys() == statuses.keys()


@pytest.mark.slow
def test_per_label_stl_per_case_and_resume(cohort, tmp_path, capsys):
    """``--per-label-stl``: OUTDIR/<name>.parts/ holds one STL per label owning faces of the
    case's result (written before its report); a case whose folder is gone is run again."""
    from atlasseg.core.runs.outputs import face_labels, safe_name

    argv = batch_args(
        cohort, cohort["patients"][:2], tmp_path, "--workers", "1", "--no-montage", "-q", "--per-label-stl"
    )
    assert main(argv) == 0
    for patient in cohort["patients"][:2]:
        mesh = read_mesh(tmp_path / f"{patient.stem}.vtp")
        flabels = face_labels(mesh.faces, mesh.labels)
        present = [int(i) for i in np.unique(flabels) if i != 0]
        parts = tmp_path / f"{patient.stem}.parts"
        assert sorted(p.name for p in parts.iterdir()) == sorted(
            f"{lid:02d}_{safe_name(mesh.table.name_of(lid))}.stl" for lid in present
        )
        for lid in present:
            part = read_mesh(parts / f"{lid:02d}_{safe_name(mesh.table.name_of(lid))}.stl")
            assert part.n_faces == int(np.sum(flabels == lid))
            assert part.n_points == len(np.unique(mesh.faces[flabels == lid]))
        assert json.loads((tmp_path / f"{patient.stem}.report.json").read_text())["label_parts"] == str(parts)
    gone = tmp_path / f"{cohort['patients'][0].stem}.parts"
    for p in gone.iterdir():
        p.unlink()
    gone.rmdir()
    capsys.readouterr()
    assert main(argv + ["--resume"]) == 0
    assert "1 ok, 0 failed, 1 skipped" in capsys.readouterr().out and gone.is_dir()
