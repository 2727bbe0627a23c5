"""Evaluation against ground truth: trajectory drift and errors (later: loops, maps)."""
