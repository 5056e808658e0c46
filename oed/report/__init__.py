"""Figures and text renderers."""
