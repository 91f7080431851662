"""Whole runs built from the domain packages: parameters (``params``), the one generator
pipeline (``pipeline``), several atlases (``fusion``), cohorts (``batch``), synthetic
validation (``validate``), accuracy (``evaluate``), files out (``outputs``) and PNGs
(``render``).
"""
