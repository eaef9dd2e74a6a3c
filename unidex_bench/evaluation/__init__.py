"""Evaluation: statistics and protocols."""
