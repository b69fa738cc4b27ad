"""The run's configuration, in one place: scenario files (``scenarios/*.toml``), the per-agent
draws, the adversary kinds (``kinds/``, one file each) and roles, the command-line flags, and
the resolved :class:`runconfig.run.RunConfig`.  It sits on ``protocol`` (the typed parameters)
and below everything that runs a flock."""
