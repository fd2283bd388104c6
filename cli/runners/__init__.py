"""Runs of a scenario: in-process and distributed, and their shared result and summary."""
