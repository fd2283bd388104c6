"""Reports drawn from finished runs (the sweep's heat maps and trade-off curve)."""
