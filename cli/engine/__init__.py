"""The engine: a team run in one process (runner, message exchange, result) and the per-step
sinks that the runner and the robot processes fill while they run."""
