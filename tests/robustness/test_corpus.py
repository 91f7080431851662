"""The fuzz corpus: every malformed file gives one line and status 2 (or is still valid), in
a subprocess under a timeout; a segfault, a hang or a traceback fails.

The fast part runs one case of each kind (a truncation, a huge count, NaN, a bad name) per
format; the whole corpus (about 80 subprocesses) is marked slow.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.robustness.corpus import build_corpus

TIMEOUT_S = 60
#: the cases of the fast part
FAST = {
    "stl-cut50",
    "ply-names",
    "off-nan",
    "vtk-cut97",
    "vtp-names",
    "ctbl-nul",
    "mrk-deep",
    "fcsv-nul",
}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return {case.name: case for case in build_corpus(tmp_path_factory.mktemp("corpus"))}


def _names() -> list[str]:
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        return [case.name for case in build_corpus(Path(tmp))]


ALL = _names()


def run_case(case) -> None:
    env = dict(os.environ, PYTHONFAULTHANDLER="1")
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "atlasseg.core.cli", *case.args],
            capture_output=True,
            text=True,
            errors="replace",
            timeout=TIMEOUT_S,
            env=env,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"{case.name}: hung (no exit within {TIMEOUT_S} s)")
    err = proc.stderr.strip().splitlines()
    assert proc.returncode >= 0, f"{case.name}: killed by signal {-proc.returncode}: {proc.stderr[-2000:]}"
    assert "Traceback" not in proc.stderr, f"{case.name}: traceback:\n{proc.stderr[-3000:]}"
    assert proc.returncode in (0, 2), f"{case.name}: exit {proc.returncode}: {proc.stderr[-2000:]}"
    if proc.returncode == 2:
        assert len(err) == 1 and err[0].startswith("atlasseg: error: "), f"{case.name}: {err}"
        assert str(case.path.parent) in err[0], f"{case.name}: no file named: {err}"
    else:
        assert not case.strict, f"{case.name}: a corrupt file was accepted: {proc.stdout[-500:]}"
        assert all(line.startswith("atlasseg: warning: ") for line in err), f"{case.name}: {err}"


@pytest.mark.parametrize("name", sorted(FAST))
def test_corpus_fast(corpus, name):
    run_case(corpus[name])


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in ALL if n not in FAST])
def test_corpus_slow(corpus, name):
    run_case(corpus[name])


def test_corpus_names_every_format_and_kind(corpus):
    kinds = {name.split("-", 1)[1] for name in corpus}
    assert {"cut05", "cut50", "cut97", "flip0", "huge", "nan", "names", "nul", "deep"} <= kinds
    prefixes = {name.split("-", 1)[0] for name in corpus}
    assert prefixes == {"stl", "ply", "obj", "off", "vtk", "vtp", "ctbl", "mrk", "fcsv", "csv"}
    assert FAST <= set(corpus)
