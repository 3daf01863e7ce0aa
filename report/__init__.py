"""Figures, metrics and HTML reports from MCAP run logs."""
