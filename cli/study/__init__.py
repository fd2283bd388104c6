"""Studies made of many runs: calibrating the thresholds, summarising a run, sweeping a grid."""
