"""The package's error types: one class per kind of failure, each a one-line message."""


class ConfigError(ValueError):
    """A user mistake in a config: the message is one line naming the field and the value."""
