"""Scenario files: loading and validation, command-line overrides, building a run."""
