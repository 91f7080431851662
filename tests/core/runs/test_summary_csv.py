"""The batch summary CSV is escaped against formulas (issue 20, item 9): a cell starting with
``= + - @``, a tab or a carriage return gets a leading ``'``; plain numbers stay numbers."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from atlasseg.core.runs.batch_cases import Case, CaseOutcome, csv_safe, write_summary


@pytest.mark.parametrize(
    "cell, expected",
    [
        ("=1+2", "'=1+2"),
        ("+cmd|' /C calc'!A0", "'+cmd|' /C calc'!A0"),
        ("-2+3", "'-2+3"),
        ("@SUM(A1)", "'@SUM(A1)"),
        ("\t=1", "'\t=1"),
        ("\r=1", "'\r=1"),
        ("-0.5", "-0.5"),
        ("+1e-3", "+1e-3"),
        ("-inf", "'-inf"),
        ("A_J", "A_J"),
        ("", ""),
        ("1=1", "1=1"),
    ],
)
def test_csv_safe(cell, expected):
    assert csv_safe(cell) == expected


def test_a_patient_named_like_a_formula_lands_escaped(tmp_path):
    patient = tmp_path / "=1+2.vtp"
    case = Case("=1+2", patient, tmp_path / "=1+2.vtp", tmp_path / "=1+2.report.json")
    report = {
        "status": "ok",
        "timings_s": {"total": 1.5},
        "rigid": {"rms": 0.25, "scale": 1.0, "failed": False},
        "labels": [{"id": 1, "vertices": 10}],
        "unlabelled_vertices": 0,
        "warnings": ["-x warned"],
    }
    ok = CaseOutcome("=1+2", "ok", "", report, 1.25)
    bad_case = Case("@b", tmp_path / "@b.vtp", tmp_path / "o.vtp", tmp_path / "o.json")
    bad = CaseOutcome("@b", "failed", '=HYPERLINK("x")')
    path = write_summary(tmp_path / "summary.csv", [ok, bad], [case, bad_case], [(1, "bone")])
    rows = list(csv.reader(Path(path).read_text(encoding="utf-8").splitlines()))
    head = rows[0]
    first = dict(zip(head, rows[1]))
    second = dict(zip(head, rows[2]))
    assert first["name"] == "'=1+2" and first["patient"] == str(patient)  # a path starts with /
    assert first["warnings"] == "'-x warned" and first["n_bone"] == "10" and first["icp_rms"] == "0.25"
    assert second["name"] == "'@b" and second["error"] == '\'=HYPERLINK("x")'
    assert not any(cell.startswith(("=", "+", "-", "@", "\t", "\r")) for row in rows for cell in row)


def test_a_deeply_nested_report_is_run_again(tmp_path):
    from atlasseg.core.runs.batch_cases import read_report

    deep = tmp_path / "r.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    assert read_report(deep) is None
