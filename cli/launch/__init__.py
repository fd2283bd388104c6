"""Starting, supervising and stopping a team (the launcher), finding it from afar, its
credentials, and the distributed runner that `fdir run --mode` drives through the launcher."""
