"""armbridge host: the daemon, the artificial synergy level, the recorder and the CLI."""

__version__ = "0.1.0"
