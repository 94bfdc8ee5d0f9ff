"""Reporting: results.json and trials.csv, report.md, the figures, and the README's and docs' generated
results blocks (make readme)."""
