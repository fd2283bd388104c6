"""The robot and plant OS processes, their clocks and the spec the launcher hands them."""
