"""Converters of external human and robot recordings into EgoX datasets."""
