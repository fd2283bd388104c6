"""fdir tests."""
