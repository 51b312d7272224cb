"""Viewers: the only modules importing rerun or matplotlib."""
