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

    edge_factor: float = _p(
        4.0,
        "the cutoff is at least this many median patient edge lengths",
        "edges",
        range=(0.0, 100.0),
    )
    mad_factor: float = _p(
        5.0,
        "... and at least median + this x 1.4826 x MAD of the donor distances",
        "robust sigmas",
        range=(0.0, 100.0),
    )

    def __post_init__(self) -> None:
        check_fields(self, "transfer cutoff.")


@dataclass(frozen=True)
class InnerParams:
    """Inner surfaces behind a labelled outer surface (``transfer.inner``; step 2 of
    :func:`atlasseg.core.labels.transfer.transfer_labels`)."""

    enabled: bool = _p(
        True,
        "a patient vertex behind its donor's surface (inside the warped "
        "atlas's bone: a CT surface's inner cortex) takes the donor's label "
        "with confidence instead of being uncertain",
    )
    max_depth: float = _p(
        0.1,
        "deepest such vertex, as a fraction of the patient's RMS radius",
        "fraction",
        range=(0.0, 1.0),
    )

    def __post_init__(self) -> None:
        check_fields(self, "transfer inner.")


@dataclass(frozen=True)
class AbsentParams:
    """Atlas labels with no patient counterpart (``transfer.absent``;
    :func:`atlasseg.core.labels.transfer.absent_labels`)."""

    enabled: bool = _p(
        True,
        "leave out atlas labels that the patient does not cover (a mandible missing from a cranium)",
    )
    min_coverage: float = _p(
        0.1,
        "a label is absent when the patient area claiming it is below this fraction of its area on the warped atlas",
        "fraction",
        range=(0.0, 1.0),
    )
    mad_factor: float = _p(
        4.0,
        "a claim must be within median + this x 1.4826 x MAD of the patient -> atlas distances",
        "robust sigmas",
        range=(1e-3, 100.0),
    )
    normal_agreement: float = _p(0.5, "a claim needs the two normals' cosine above this", "cosine", range=(-1.0, 1.0))

    def __post_init__(self) -> None:
        check_fields(self, "transfer absent.")


@dataclass(frozen=True)
class ConfidenceParams:
    """The per-vertex confidence and its *uncertain* flag, "likely wrong"
    (``transfer.confidence``; step 5 of :func:`atlasseg.core.labels.transfer.transfer_labels`).
    The label margin is measured along the surface, in a scale made from the fit itself: the
    atlas's vertex spacing on the patient plus the fit's noise
    (:mod:`atlasseg.core.labels.confidence`). Calibrated on the validation cases
    (:mod:`atlasseg.core.runs.validate`, seeds 0-5): confidence below ``flag_below`` marks
    4.7-6.5 % of each case's surface (5.4 % on average) and holds 62-76 % of its wrong labels
    (68.7 %); on the bundled sample patient, a right fit of a real skull, it marks 2.0 % (the
    former margin over the median residual: 5.7 %, 68.8 % and 8.9 %)."""

    margin_factor: float = _p(
        0.8,
        "a vertex is fully confident when the nearest atlas vertex of another label is, along the "
        "surface, this many atlas vertex spacings (plus the noise term) past the nearest of its own; 0 = no margin",
        "atlas spacings",
        range=(0.0, 100.0),
    )
    noise_factor: float = _p(
        2.0,
        "... plus this many times the fit's noise (the median difference between a vertex's "
        "distance to the warped atlas and its mesh neighbours' mean)",
        "noise",
        range=(0.0, 100.0),
    )
    flag_below: float = _p(
        0.3,
        "vertices whose confidence is below this are flagged uncertain (likely wrong)",
        "confidence",
        range=(0.0, 1.0),
    )
    neighbours: int = _p(8, "atlas vertices searched for the nearest one of another label", "vertices", range=(2, 64))

    def __post_init__(self) -> None:
        check_fields(self, "transfer confidence.")


@dataclass(frozen=True)
class NotSkullParams:
    """Patient surface with no counterpart on the registered atlas gets label 0, "other"
    (``transfer.not_skull``; :mod:`atlasseg.core.labels.not_skull`)."""

    enabled: bool = _p(
        True,
        "label surface far from the registered atlas (holders, table, "
        "cradle, vertebrae, stray pieces) 0, other, and keep it out of the matching",
    )
    edge_factor: float = _p(
        4.0,
        "a vertex is far beyond at least this many median patient edge lengths from the atlas",
        "edges",
        range=(0.0, 100.0),
    )
    mad_factor: float = _p(
        5.0,
        "... and beyond median + this x 1.4826 x MAD of the distances",
        "robust sigmas",
        range=(1.0, 100.0),
    )
    component_share: float = _p(
        0.5,
        "a connected piece of the patient is other when at least this share of its area is far",
        "fraction",
        range=(0.01, 1.0),
    )
    region_min_share: float = _p(
        0.005,
        "a far region of a piece that is mostly skull is other "
        "when its far area is at least this share of the patient's",
        "fraction",
        range=(0.0, 1.0),
    )
    grow_factor: float = _p(
        0.5,
        "such a region extends through the vertices beyond this x the far distance",
        "x far distance",
        range=(0.1, 1.0),
    )

    def __post_init__(self) -> None:
        check_fields(self, "transfer not_skull.")


@dataclass(frozen=True)
class TransferParams:
    """Options of the label transfer (the ``transfer`` section;
    :func:`atlasseg.core.labels.transfer.transfer_labels`), with the automatic cutoff, the
    inner surfaces, the absent labels, the confidence and the not-skull class as
    sub-sections."""

    k: int = _p(
        1,
        "1 = the paper's nearest neighbour (FNN); more = a distance-weighted vote of the k nearest atlas vertices",
        "vertices",
        range=(1, 100),
    )
    max_distance: float | None = _p(
        None,
        "donor distance beyond which a vertex is uncertain; empty = automatic",
        "patient units",
        range=(1e-12, 1e12),
    )
    fill: bool = _p(True, "uncertain vertices take the label of the geodesically closest confident vertex")
    min_island_size: int = _p(
        0,
        "same-label islands smaller than this are relabelled; 0 = automatic (0.05 % of the patient), -1 = off",
        "vertices",
        range=(-1, 10_000_000),
    )
    cleanup: bool = _p(True, "false = the paper's plain FNN (no fill, no island removal)")
    exclude_labels: tuple[int | str, ...] = _p(
        (), "atlas labels (ids or names) the patient never gets (also --exclude-labels)"
    )
    cutoff: CutoffParams = field(
        default_factory=CutoffParams,
        metadata={"help": "the automatic uncertainty cutoff", "unit": ""},
    )
    inner: InnerParams = field(
        default_factory=InnerParams,
        metadata={"help": "inner surfaces under a labelled surface", "unit": ""},
    )
    absent: AbsentParams = field(
        default_factory=AbsentParams,
        metadata={"help": "atlas labels without a patient counterpart", "unit": ""},
    )
    confidence: ConfidenceParams = field(
        default_factory=ConfidenceParams,
        metadata={"help": "the confidence and its uncertain flag", "unit": ""},
    )
    not_skull: NotSkullParams = field(
        default_factory=NotSkullParams,
        metadata={"help": "surface that is not skull (label 0, other)", "unit": ""},
    )

    def __post_init__(self) -> None:
        check_fields(self, "transfer ")
        if isinstance(self.exclude_labels, (str, int)):
            raise ConfigError(
                f"transfer exclude_labels must be a list of label ids or names, got {self.exclude_labels!r}"
            )
