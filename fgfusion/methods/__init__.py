"""Adapters from fgfusion Sequences to the estimators (thesis baseline, peers)."""
