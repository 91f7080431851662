"""The Qt-free model of atlasseg-gui: documents, landmarks, review, export and run state.

Nothing under this package imports Qt, pyvistaqt or VTK (an import contract in
``pyproject.toml`` says so, and ``tests/app_model`` runs with Qt blocked). The widgets,
tools and viewport call into it; it never calls back into them.
"""
