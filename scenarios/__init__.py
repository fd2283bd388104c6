"""The scenario files shipped with fdir (package data: `fdir run paper_experiment` finds them)."""
