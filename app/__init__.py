"""atlasseg-gui: the PySide6 + pyvistaqt atlas editor. The only package that imports Qt."""
