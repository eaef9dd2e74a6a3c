"""Leaderboards: result files with provenance, and the README/HTML pages built from them."""
