"""The live views of a running team: the terminal view and the Foxglove WebSocket server."""
