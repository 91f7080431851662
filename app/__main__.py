"""``atlasseg-gui [--atlas A] [--patient P] [--screenshot PNG]`` (also ``python -m atlasseg.app``).

With ``--screenshot`` the window opens the files, renders, writes a PNG of the whole window
and exits 0 (2 if a file cannot be opened or the PNG cannot be written, with the one-line
reason on stderr).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path

from atlasseg.core.startup import configure as _configure

_configure()  # before numpy loads (see atlasseg.core.startup)

#: Callables ``hook(window, args)`` run after the window is built and the files are open
#: (the segmentation workflow registers its ``--run`` / ``--stage`` handling here).
STARTUP_HOOKS: list[Callable] = []


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="atlasseg-gui", description="atlasseg atlas editor")
    p.add_argument(
        "--atlas",
        metavar="A",
        help="atlas or mesh to open for editing (default: the bundled atlas)",
    )
    p.add_argument(
        "--patient",
        metavar="P",
        help="patient mesh to segment (sample: the bundled sample patient)",
    )
    p.add_argument(
        "--screenshot",
        metavar="PNG",
        help="open the files, render, save a PNG of the whole window and exit",
    )
    p.add_argument("--size", default="1400x900", help="window size WxH (default 1400x900)")
    p.add_argument("--no-recovery", action="store_true", help="do not offer to recover unsaved work")
    from atlasseg.app.segment.cli import add_arguments as add_segment_arguments  # --run, --stage

    add_segment_arguments(p)
    return p


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        return max(w, 200), max(h, 200)
    except ValueError:
        raise SystemExit(f"atlasseg-gui: error: --size must look like 1400x900, got {text!r}") from None


def _install_excepthook(win) -> None:
    """An unexpected error in a slot: autosave, a one-line dialog, the traceback on stderr."""
    import traceback

    previous = sys.excepthook

    def hook(etype, value, tb):
        traceback.print_exception(etype, value, tb, file=sys.stderr)
        try:
            win.autosave_now()
            from PySide6 import QtWidgets

            QtWidgets.QMessageBox.critical(
                win,
                "atlasseg: unexpected error",
                f"{etype.__name__}: {value}\n\nYour work was autosaved; please report this.",
            )
        except Exception:  # noqa: BLE001 - never raise from the hook itself
            previous(etype, value, tb)

    sys.excepthook = hook


def main(argv: list[str] | None = None) -> int:  # noqa: C901 - one branch per command-line option, read top to bottom
    args = build_parser().parse_args(argv)
    size = _size(args.size)
    from atlasseg.core.bundled import resolve_atlas, sample_patient

    if args.atlas:
        args.atlas = str(resolve_atlas(args.atlas))  # "default": the bundled atlas
    if args.patient == "sample":
        args.patient = str(sample_patient())
    for opt in ("atlas", "patient"):
        val = getattr(args, opt)
        if val and not Path(val).exists():
            print(f"atlasseg-gui: error: {val}: no such file", file=sys.stderr)
            return 2
    if (
        not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
        and sys.platform.startswith("linux")
        and os.environ.get("QT_QPA_PLATFORM") != "offscreen"
    ):
        # the 3-D view needs an X/Wayland display even for --screenshot
        print(
            "atlasseg-gui: error: no display (set DISPLAY, or run under xvfb-run -a -s '-screen 0 1600x1000x24')",
            file=sys.stderr,
        )
        return 2

    from PySide6 import QtCore, QtWidgets

    from atlasseg.app.main_window import MainWindow

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(sys.argv[:1])
    app.setApplicationName("atlasseg-gui")
    app.setOrganizationName("atlasseg")
    shot = args.screenshot is not None
    settings = None
    if shot:  # a screenshot run must not depend on (or change) the user's saved layout
        import tempfile

        tmp = tempfile.mkdtemp(prefix="atlasseg-shot-")
        settings = QtCore.QSettings(str(Path(tmp) / "settings.ini"), QtCore.QSettings.Format.IniFormat)
        win = MainWindow(settings, recovery_dir=Path(tmp) / "recovery", interactive=False)
    else:
        win = MainWindow(settings)
    from atlasseg.app.segment import install as install_segment  # Segment menu and docks
    from atlasseg.app.segment.cli import startup_hook as segment_startup

    install_segment(win)
    if segment_startup not in STARTUP_HOOKS:
        STARTUP_HOOKS.append(segment_startup)
    if not shot:
        _install_excepthook(win)
    win.resize(*size)
    win.show()
    app.processEvents()
    if not shot and not args.no_recovery:
        win.offer_recovery()
    status = 0
    if args.atlas and not win.open_file(args.atlas, "atlas"):
        status = 2
    if args.patient and not win.open_file(args.patient, "patient"):
        status = 2
    for hook in STARTUP_HOOKS:
        hook(win, args)
    if shot:
        for msg in dict.fromkeys(win.errors):  # each reason once
            print(f"atlasseg-gui: error: {msg}", file=sys.stderr)
        if win.errors:  # a failed file, parameter or run: no screenshot, non-zero exit
            status = 2
        if status == 0:
            for _ in range(5):
                app.processEvents()
            try:
                win.save_screenshot(args.screenshot)
            except Exception as exc:  # noqa: BLE001 - OSError, or no GL context for the view
                print(f"atlasseg-gui: error: {exc}", file=sys.stderr)
                status = 2
        win.close()
        app.processEvents()
        return status
    return int(app.exec())


if __name__ == "__main__":
    sys.exit(main())
