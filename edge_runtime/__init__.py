"""Everything that runs on the vessel. Never imports torch or `training`."""

__version__ = "0.1.0"
