"""Evaluation: per-query errors, recall at thresholds, medians, recall curves."""

from .metrics import EvalReport, GroupSummary, QueryError, evaluate, format_table, load_reference

__all__ = ["EvalReport", "GroupSummary", "QueryError", "evaluate", "format_table", "load_reference"]
