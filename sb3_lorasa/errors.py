"""The exceptions shared across sb3-lorasa's modules and scripts."""


class ConfigError(ValueError):
    """A bad flag, env name or checkpoint: the scripts print it as one line and exit."""
