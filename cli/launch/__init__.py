"""Starting, supervising and stopping a team; the team state file."""
