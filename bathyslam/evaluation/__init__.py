"""Evaluation: trajectory drift and errors, loop detection (PR, AP), false-loop injection,
and the metrics of a finished run."""
