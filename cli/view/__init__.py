"""The live terminal view of a running team."""
