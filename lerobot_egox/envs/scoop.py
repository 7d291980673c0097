"""Scoop (placeholder module replaced below)."""
