"""The rigid verdict separates right fits from wrong ones (issue 21): partial scans and scans
with objects that are not skull are not failed, reversed, upside-down, turned and mirrored
fits and other objects are (the case set of ``tests/verdict_cases.py``)."""

from __future__ import annotations

import pytest

from tests.helpers import bundled_atlas
from tests.verdict_cases import confusion, fixed_cases, iter_cases


@pytest.fixture(scope="module")
def atlas():
    return bundled_atlas()


def _errors(cases):
    return [
        f"{c.name}: right={c.right} failed={c.failed} ({c.message[:160]})"
        for c in cases
        if c.right is not None and c.right == c.failed
    ]


@pytest.mark.slow
def test_fixed_poses_are_judged_right(atlas):
    """Whole, cranium only with a holder's bars, top cropped: the true pose passes; reversed,
    upside down, turned 90 deg and the mirrored atlas laid over the true place fail."""
    cases = list(fixed_cases(atlas))
    assert len(cases) == 15
    assert all(c.right is not None for c in cases)
    assert not _errors(cases), "\n".join(_errors(cases))
    mirrored = [c for c in cases if c.kind == "mirrored atlas"]
    assert all("opposite ways" in c.message for c in mirrored)
    reversed_ = [c for c in cases if c.kind == "reversed"]
    assert all("do not lie on each other" in c.message for c in reversed_)


@pytest.mark.slow
@pytest.mark.full
@pytest.mark.timeout(3600)  # 9 min at load 4 on 2 cores: 100 fits, 62 registered
def test_whole_case_set_has_no_false_alarm_and_no_miss(atlas):
    cases = list(iter_cases(atlas))
    # built half right (the true and the found poses), half wrong; each is then labelled
    # by where its atlas lands (a found pose that lands wrong is a wrong fit)
    built_right = sum(c.kind in ("true pose", "found pose") for c in cases)
    assert built_right == len(cases) - built_right == 50
    counts = confusion(cases)
    n_right = counts[(True, False)] + counts[(True, True)]
    n_wrong = counts[(False, False)] + counts[(False, True)]
    assert n_right >= 45 and n_wrong >= 45, counts
    assert sum(c.right is None for c in cases) <= 2
    assert counts[(True, True)] == 0 and counts[(False, False)] == 0, "\n".join(_errors(cases))
