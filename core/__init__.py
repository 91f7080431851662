"""atlasseg core: headless data model, I/O and numerics. Never imports Qt."""

__all__ = ["AtlassegError", "Label", "LabelTable", "LabelledMesh"]
__version__ = "0.1.0"

_LAZY = {
    "AtlassegError": "atlasseg.core.errors",
    "Label": "atlasseg.core.mesh",
    "LabelTable": "atlasseg.core.mesh",
    "LabelledMesh": "atlasseg.core.mesh",
}


def __getattr__(name: str):
    """``from atlasseg.core import LabelledMesh`` imports the mesh module (numpy) on first use,
    so that ``atlasseg --help`` needs no numerics."""
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
