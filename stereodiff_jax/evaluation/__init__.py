"""Scoring: metrics, benchmark evaluation, diagnostics, uncertainty, baselines, figures."""
