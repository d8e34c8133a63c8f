"""The exceptions shared across sb3-lorasa's modules and scripts."""


class ConfigError(ValueError):
    """A bad flag, env name or checkpoint: the scripts print it as one line and exit."""


class NonFiniteLoss(RuntimeError):
    """A NaN or inf loss in an update: the scripts stop in one line, keeping the last good checkpoint."""
