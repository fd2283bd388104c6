"""The robot and plant OS processes, their clocks, the spec the launcher hands them, the team
state file, and the lifeline that ends a child with its launcher."""
