"""Dock panels: label table, history, reference images, tool options."""
