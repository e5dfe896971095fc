"""The one exception type the CLI turns into a one-line message instead of a traceback."""


class ConfigError(ValueError):
    """A problem the user can fix (a config value, a file, a dataset); the message names it and the fix."""


class RewardFunctionError(ConfigError):
    """A reward function raised, or returned something that is not one finite number (or None) per sample."""
