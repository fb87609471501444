"""crowdpilot: robots that walk through crowds the way people do."""

from crowdpilot.envs import register_envs

__version__ = "0.1.0"

register_envs()
