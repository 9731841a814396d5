"""Figures, the Meshcat 3D view and the report folder."""
