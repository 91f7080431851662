"""Scans: reading DICOM/NIfTI/NRRD/MetaImage with their geometry (``reading``), the bone
surface (``surface``) and label maps on the scan's grid (``labelmap``).
"""
