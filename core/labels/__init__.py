"""Labels on a mesh: painting (``paint``), undo (``history``), atlases from parts (``parts``)
and the transfer of labels from the warped atlas to the patient (``transfer``).
"""
