"""``atlasseg-gui --run --stage STAGE``: run the segmentation at start-up, show a stage.

``add_arguments(parser)`` adds the options to the editor's parser; ``startup_hook(window,
args)`` (an ``app.__main__.STARTUP_HOOKS`` entry) takes the ``--atlas`` / ``--patient`` files
as the segmentation inputs, runs the pipeline when ``--run`` is given (blocking until it
ends when a ``--screenshot`` follows, so the picture shows the result) and shows the stage.
"""

from __future__ import annotations

STAGE_CHOICES = ("input", "rigid", "elastic", "labels")


def add_arguments(parser) -> None:
    from atlasseg.core.runs.params import PRESETS

    g = parser.add_argument_group("segmentation")
    g.add_argument(
        "--run",
        action="store_true",
        help="segment the patient with the atlas at start-up (defaults: the bundled ones)",
    )
    g.add_argument(
        "--stage",
        choices=STAGE_CHOICES,
        help="show this stage of the segmentation (input, rigid, elastic, labels)",
    )
    g.add_argument("--preset", dest="seg_preset", choices=tuple(PRESETS), help="segmentation parameters preset")
    g.add_argument("--config", dest="seg_config", metavar="P.json", help="segmentation parameters as JSON")
    g.add_argument("--seed", dest="seg_seed", type=int, help="segmentation random seed")


def params_from(args):
    """SegmentParams from --preset / --config / --seed (as ``atlasseg segment`` builds them)."""
    from dataclasses import replace

    from atlasseg.core.runs.params import SegmentParams, preset_params

    base = preset_params(args.seg_preset) if getattr(args, "seg_preset", None) else None
    if getattr(args, "seg_config", None):
        params = SegmentParams.from_json(args.seg_config, base=base)
    else:
        params = base or SegmentParams()
    if getattr(args, "seg_seed", None) is not None:
        params = replace(params, seed=int(args.seg_seed))
    return params


def startup_hook(window, args) -> None:
    from PySide6 import QtCore, QtWidgets

    from atlasseg.core.errors import AtlassegError

    wf = getattr(window, "segment", None)
    if wf is None:
        from atlasseg.app.segment import install

        wf = install(window)
    ctl = wf.controller
    if getattr(args, "atlas", None):
        ctl.set_atlas_path(args.atlas)
    if getattr(args, "patient", None):
        ctl.set_patient_path(args.patient)
    wf.run_panel.sync_from_controller()
    try:
        params = params_from(args)
    except AtlassegError as exc:
        window.show_error(str(exc), title="Segmentation parameters")
        return
    wf.run_panel.params_panel.set_params(params)
    ctl.set_params(params)
    run = bool(getattr(args, "run", False))
    stage = getattr(args, "stage", None)
    if stage or run or getattr(args, "patient", None):
        wf.show_input_preview()
    if getattr(args, "patient", None) and not stage:
        window.switch_workspace("segment")  # atlas and patient side by side, each framed
    if run:
        loop = QtCore.QEventLoop()
        ctl.running_changed.connect(lambda running: None if running else loop.quit())
        if ctl.start() and getattr(args, "screenshot", None) is not None:
            loop.exec()  # block: the screenshot must show the result
            QtWidgets.QApplication.processEvents()
    if stage:
        wf.show_stage(stage)
        if getattr(args, "screenshot", None) is not None:
            wf.layout_for_screenshot()
