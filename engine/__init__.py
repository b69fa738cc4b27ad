"""What combines the agents' law with the world in one process, without any transport: the
in-process reference runner (``engine.runner``), the one lockstep runs are checked against."""
