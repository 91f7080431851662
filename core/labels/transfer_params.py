"""Options of the label transfer: the ``transfer`` section and its sub-sections.

Each field's help, unit and range live in its :func:`~atlasseg.core.fields.param_field`
metadata and only there; ``__post_init__`` checks them with
:func:`~atlasseg.core.fields.check_fields`, so a bad value raises
:class:`~atlasseg.core.errors.ConfigError` naming the key ("transfer cutoff.mad_factor must
be ..., got ..."). What the options do is told step by step in
:mod:`atlasseg.core.labels.transfer`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from atlasseg.core.errors import ConfigError
from atlasseg.core.fields import check_fields
from atlasseg.core.fields import param_field as _p


@dataclass(frozen=True)
class CutoffParams:
    """The automatic uncertainty cutoff (``transfer.cutoff``; step 2 of
    :func:`atlasseg.core.labels.transfer.transfer_labels`)."""

    edge_factor: float = _p(4.0, "the cutoff is at least this many median patient edge "
                            "lengths", "edges", range=(0.0, 100.0))
    mad_factor: float = _p(5.0, "... and at least median + this x 1.4826 x MAD of the donor "
                           "distances", "robust sigmas", range=(0.0, 100.0))

    def __post_init__(self) -> None:
        check_fields(self, "transfer cutoff.")


@dataclass(frozen=True)
class InnerParams:
    """Inner surfaces behind a labelled outer surface (``transfer.inner``; step 2 of
    :func:`atlasseg.core.labels.transfer.transfer_labels`)."""

    enabled: bool = _p(True, "a patient vertex behind its donor's surface (inside the warped "
                       "atlas's bone: a CT surface's inner cortex) takes the donor's label "
                       "with confidence instead of being uncertain")
    max_depth: float = _p(0.1, "deepest such vertex, as a fraction of the patient's RMS "
                          "radius", "fraction", range=(0.0, 1.0))

    def __post_init__(self) -> None:
        check_fields(self, "transfer inner.")


@dataclass(frozen=True)
class AbsentParams:
    """Atlas labels with no patient counterpart (``transfer.absent``;
    :func:`atlasseg.core.labels.transfer.absent_labels`)."""

    enabled: bool = _p(True, "leave out atlas labels that the patient does not cover (a "
                       "mandible missing from a cranium)")
    min_coverage: float = _p(0.1, "a label is absent when the patient area claiming it is "
                             "below this fraction of its area on the warped atlas", "fraction",
                             range=(0.0, 1.0))
    mad_factor: float = _p(4.0, "a claim must be within median + this x 1.4826 x MAD of the "
                           "patient -> atlas distances", "robust sigmas", range=(1e-3, 100.0))
    normal_agreement: float = _p(0.5, "a claim needs the two normals' cosine above this",
                                 "cosine", range=(-1.0, 1.0))

    def __post_init__(self) -> None:
        check_fields(self, "transfer absent.")


@dataclass(frozen=True)
class TransferParams:
    """Options of the label transfer (the ``transfer`` section;
    :func:`atlasseg.core.labels.transfer.transfer_labels`), with the automatic cutoff, the
    inner surfaces and the absent labels as sub-sections."""

    k: int = _p(1, "1 = the paper's nearest neighbour (FNN); more = a distance-weighted vote "
                "of the k nearest atlas vertices", "vertices", range=(1, 100))
    max_distance: float | None = _p(None, "donor distance beyond which a vertex is uncertain; "
                                    "empty = automatic", "patient units", range=(1e-12, 1e12))
    fill: bool = _p(True, "uncertain vertices take the label of the geodesically closest "
                    "confident vertex")
    min_island_size: int = _p(0, "same-label islands smaller than this are relabelled; 0 = "
                              "automatic (0.05 % of the patient), -1 = off", "vertices",
                              range=(-1, 10_000_000))
    cleanup: bool = _p(True, "false = the paper's plain FNN (no fill, no island removal)")
    exclude_labels: tuple[int | str, ...] = _p((), "atlas labels (ids or names) the patient "
                                               "never gets (also --exclude-labels)")
    cutoff: CutoffParams = field(default_factory=CutoffParams,
                                 metadata={"help": "the automatic uncertainty cutoff", "unit": ""})
    inner: InnerParams = field(default_factory=InnerParams,
                               metadata={"help": "inner surfaces under a labelled surface",
                                         "unit": ""})
    absent: AbsentParams = field(default_factory=AbsentParams,
                                 metadata={"help": "atlas labels without a patient counterpart",
                                           "unit": ""})

    def __post_init__(self) -> None:
        check_fields(self, "transfer ")
        if isinstance(self.exclude_labels, (str, int)):
            raise ConfigError(f"transfer exclude_labels must be a list of label ids or names, "
                              f"got {self.exclude_labels!r}")
