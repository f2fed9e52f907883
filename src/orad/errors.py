"""User-facing errors.

`OradError` means "the input is wrong", not "the code is wrong": the CLI prints its message (which names the
file or option and the problem) and exits with status 2, without a traceback.
"""


class OradError(Exception):
    """Bad input from the user: a file, a dataset, a config value or a run directory."""


class DatasetError(OradError):
    """A dataset file that is missing, malformed or does not fit the environment."""


class ConfigError(OradError):
    """A config value (CLI option or config object field) that is out of range or unknown."""


class PolicyError(OradError):
    """A policy whose outputs are unusable: the wrong size for the environment, NaN or infinite."""


class RunDirError(OradError):
    """A run directory that is missing, incomplete, or holds a different run."""


class DiskFullError(OradError):
    """A write that ran out of space (a full disk, a quota, a file-size limit); what was there before is intact."""
