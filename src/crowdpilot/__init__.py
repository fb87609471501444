"""crowdpilot: robots that walk through crowds the way people do."""

__version__ = "0.1.0"
