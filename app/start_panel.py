"""The first screen: what to do when no mesh is open.

Open an atlas, paint a new one (open a bare mesh: the default skull labels are added), open a
CT scan (a volume file or a DICOM folder: the Segment workspace with the scan as the patient
and the default atlas), segment the bundled sample, reopen a recent file, or drop a mesh, a
scan or a DICOM folder on the window.
"""

from __future__ import annotations

from pathlib import Path

from PySide6 import QtCore, QtWidgets


class StartPanel(QtWidgets.QWidget):
    """Buttons for the first steps; the window connects the signals."""

    open_atlas = QtCore.Signal()
    paint_new = QtCore.Signal()
    segment_sample = QtCore.Signal()
    open_scan = QtCore.Signal()
    open_dicom = QtCore.Signal()
    open_recent = QtCore.Signal(str)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.setObjectName("start_panel")
        self.setAcceptDrops(False)  # drops go to the main window
        title = QtWidgets.QLabel(
            "<h1>atlasseg</h1><p>Paint an atlas of the skull's bones, then segment patients with it.</p>"
        )
        title.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)

        def big(text: str, tip: str, signal) -> QtWidgets.QPushButton:
            b = QtWidgets.QPushButton(text)
            b.setMinimumHeight(44)
            b.setToolTip(tip)
            b.clicked.connect(signal)
            return b

        self.open_button = big("Open an atlas…", "Open a labelled mesh to edit (Ctrl+O)", self.open_atlas)
        self.paint_button = big(
            "Paint a new atlas…",
            "Open a bare skull mesh; the nine default bone labels are added, ready to paint",
            self.paint_new,
        )
        self.scan_button = big(
            "Open a CT scan…",
            "Segment a patient's CT: a .nii, .nii.gz, .nrrd or .mha "
            "file (Segment workspace, the scan as the patient, the default atlas)",
            self.open_scan,
        )
        self.dicom_button = QtWidgets.QPushButton("…or a DICOM folder")
        self.dicom_button.setFlat(True)
        self.dicom_button.setToolTip("Choose the folder of a DICOM CT series")
        self.dicom_button.clicked.connect(self.open_dicom)
        self.sample_button = big(
            "Segment the sample",
            "Segment the bundled sample patient with the bundled atlas (Segment workspace, F5 runs)",
            self.segment_sample,
        )
        self.recent = QtWidgets.QListWidget()
        self.recent.setToolTip("Double-click to open again")
        self.recent.setMaximumHeight(150)
        self.recent.itemActivated.connect(lambda it: self.open_recent.emit(it.data(QtCore.Qt.ItemDataRole.UserRole)))
        self.recent_title = QtWidgets.QLabel("<b>Recent files</b>")
        drop = QtWidgets.QLabel(
            "…or drop a mesh (STL, PLY, OBJ, VTK, VTP, OFF), a CT scan (NIfTI, NRRD, "
            "MHA), a DICOM folder or a picture here"
        )
        drop.setWordWrap(True)
        drop.setObjectName("drop_hint")
        drop.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        drop.setMinimumHeight(80)
        drop.setStyleSheet("border: 2px dashed #888; border-radius: 8px; color: #888")

        box = QtWidgets.QWidget()
        box.setMaximumWidth(520)
        lay = QtWidgets.QVBoxLayout(box)
        lay.addWidget(title)
        for b in (
            self.open_button,
            self.paint_button,
            self.scan_button,
            self.dicom_button,
            self.sample_button,
        ):
            lay.addWidget(b)
        lay.addSpacing(12)
        lay.addWidget(self.recent_title)
        lay.addWidget(self.recent)
        lay.addSpacing(12)
        lay.addWidget(drop)
        outer = QtWidgets.QHBoxLayout(self)
        outer.addStretch(1)
        col = QtWidgets.QVBoxLayout()
        col.addStretch(1)
        col.addWidget(box)
        col.addStretch(2)
        outer.addLayout(col)
        outer.addStretch(1)

    def set_recent(self, paths: list[str]) -> None:
        self.recent.clear()
        for p in paths:
            it = QtWidgets.QListWidgetItem(f"{Path(p).name}  —  {Path(p).parent}")
            it.setData(QtCore.Qt.ItemDataRole.UserRole, p)
            it.setToolTip(p)
            self.recent.addItem(it)
        self.recent.setVisible(bool(paths))
        self.recent_title.setVisible(bool(paths))
