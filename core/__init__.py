"""atlasseg core: headless data model, I/O and numerics. Never imports Qt."""

from atlasseg.core.errors import AtlassegError
from atlasseg.core.mesh import Label, LabelledMesh, LabelTable

__all__ = ["AtlassegError", "Label", "LabelTable", "LabelledMesh"]
__version__ = "0.1.0"
