"""Metrics (F-score, semantic IoU) and reports."""
