"""Built-in scenario files (TOML), listed by ``crowdpilot scenarios``."""
