"""Process-wide settings that must be made before numpy loads.

The ``atlasseg`` command and ``atlasseg-gui`` call :func:`configure` first thing; batch
workers inherit it through their environment.

Transparent huge pages: numpy asks the kernel (``madvise``) for huge pages on every large
array. Where the kernel then compacts memory at each page fault (THP ``defrag`` set to
``madvise``, the default of many distributions) and cannot get huge pages anyway (a VM,
fragmented memory), every first touch of fresh memory stalls. On the 2-core CI machine
(``AnonHugePages: 0``) first-touching a new 128 MB array took 294 ms with numpy's default
and 43 ms without; a whole 2M-vertex ``segment`` went 14.2 -> 12.6 s and a mouse pair
2.91 -> 2.80 s (mean of 5). ``NUMPY_MADVISE_HUGEPAGE=1`` in the environment keeps numpy's
default.
"""

from __future__ import annotations

import os

#: numpy's switch (read once, when numpy is imported)
HUGEPAGE_ENV = "NUMPY_MADVISE_HUGEPAGE"


def configure() -> None:
    """Make this process's settings unless the user chose them (environment variables that
    are already set are left alone). Without effect once numpy is imported."""
    os.environ.setdefault(HUGEPAGE_ENV, "0")
