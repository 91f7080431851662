"""atlasseg core: headless data model, I/O and numerics. Never imports Qt."""

from core.errors import AtlassegError
from core.mesh import Label, LabelTable, LabelledMesh

__all__ = ["AtlassegError", "Label", "LabelTable", "LabelledMesh"]
__version__ = "0.1.0"
