"""One thread setting: ATLASSEG_THREADS, --threads, limit_threads (core.threads)."""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from atlasseg.core import threads
from atlasseg.core.errors import ConfigError


@pytest.fixture(autouse=True)
def _no_env(monkeypatch):
    monkeypatch.delenv(threads.ENV, raising=False)


def test_default_is_the_available_cores():
    assert threads.n_threads() == threads.available_cores() >= 1


def test_environment_variable(monkeypatch):
    monkeypatch.setenv(threads.ENV, "3")
    assert threads.n_threads() == 3
    for bad in ("0", "-2", "many", "1.5"):
        monkeypatch.setenv(threads.ENV, bad)
        with pytest.raises(ConfigError, match=threads.ENV):
            threads.n_threads()


def test_limit_threads_nests_and_restores(monkeypatch):
    monkeypatch.setenv(threads.ENV, "4")
    with threads.limit_threads(2) as n:
        assert n == 2 and threads.n_threads() == 2
        with threads.limit_threads(1):
            assert threads.n_threads() == 1
        assert threads.n_threads() == 2
        with threads.limit_threads(None) as inner:  # None keeps the setting in force
            assert inner == 2
    assert threads.n_threads() == 4
    with pytest.raises(ConfigError, match="threads"):
        with threads.limit_threads(0):
            pass


def test_limit_caps_blas_kdtree_and_pool():
    before = {m["internal_api"]: m["num_threads"] for m in threadpool_info()}
    with threads.limit_threads(1):
        assert all(m["num_threads"] == 1 for m in threadpool_info())
        assert threads.kdtree_workers(10**6) == 1
        assert threads.pool()._max_workers == 1
    after = {m["internal_api"]: m["num_threads"] for m in threadpool_info()}
    assert after == before
    with threads.limit_threads(2):
        assert threads.kdtree_workers(10**6) == 2
        assert threads.kdtree_workers(100) == 1  # small queries stay on the calling thread
        assert threads.pool()._max_workers == 2


def test_results_do_not_depend_on_the_thread_count(rng):
    from atlasseg.core.registration.elastic import fit_tps

    src = rng.uniform(-50, 50, size=(300, 3))
    spline = fit_tps(src, src + np.sin(src / 20.0))
    x = rng.uniform(-60, 60, size=(200_000, 3))
    with threads.limit_threads(1):
        one = spline(x, chunk_size=5000)
    with threads.limit_threads(2):
        two = spline(x, chunk_size=5000)
    np.testing.assert_array_equal(one, two)


def test_cli_flag_sets_the_setting_for_the_command_and_its_workers(monkeypatch):
    from atlasseg.core.cli.common import add_threads_option, with_threads
    from atlasseg.core.runs.batch import THREAD_ENV

    for key in THREAD_ENV:
        monkeypatch.delenv(key, raising=False)
    parser = argparse.ArgumentParser()
    add_threads_option(parser)
    seen = {}

    def command(args):
        seen["n"] = threads.n_threads()
        seen["blas"] = {m["num_threads"] for m in threadpool_info()}
        seen["env"] = {k: os.environ.get(k) for k in THREAD_ENV}
        return 0

    assert with_threads(command)(parser.parse_args(["--threads", "1"])) == 0
    assert seen["n"] == 1 and seen["blas"] <= {1}
    assert set(seen["env"].values()) == {"1"}  # spawned workers inherit it
    with pytest.raises(ConfigError, match="--threads"):
        with_threads(command)(parser.parse_args(["--threads", "0"]))
    for key in THREAD_ENV:
        monkeypatch.delenv(key, raising=False)
    with_threads(command)(parser.parse_args([]))
    assert seen["n"] == threads.available_cores()


def test_batch_workers_get_cores_over_workers(monkeypatch):
    from atlasseg.core.runs.batch import limited_thread_env

    with limited_thread_env(1):
        assert os.environ[threads.ENV] == "1"
        assert threads.n_threads() == 1
    assert threads.ENV not in os.environ


def test_vtk_smp_follows_the_thread_setting():
    """VTK's SMP algorithms run on the STDThread backend with the thread setting."""
    from vtkmodules.vtkCommonCore import vtkSMPTools

    with threads.limit_threads(1):
        threads.vtk_smp()
        assert vtkSMPTools.GetBackend() == "STDThread"
        assert vtkSMPTools.GetEstimatedNumberOfThreads() == 1
    with threads.limit_threads(2):
        threads.vtk_smp()
        assert vtkSMPTools.GetEstimatedNumberOfThreads() == 2
    # another thread (a GUI worker) leaves VTK's setting alone
    import threading

    with threads.limit_threads(1):
        t = threading.Thread(target=threads.vtk_smp)
        t.start()
        t.join()
    assert vtkSMPTools.GetEstimatedNumberOfThreads() == 2


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_lower_thread_priority_lowers_only_the_calling_thread():
    import threading

    from atlasseg.core.threads import BACKGROUND_NICE, lower_thread_priority

    main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen = {}

    def work():
        tid = threading.get_native_id()
        seen["ok"] = lower_thread_priority()
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, tid)

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert seen["ok"] and seen["nice"] == max(main_nice, BACKGROUND_NICE)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_nice  # this thread unchanged
