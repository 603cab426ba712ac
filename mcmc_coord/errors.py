"""Errors a user can act on. Each names the problem; the CLI prints it and exits with status 2."""


class McmcCoordError(Exception):
    """Base of every error caused by input, configuration or data (not by a bug)."""


class ConfigError(McmcCoordError, ValueError):
    """The configuration cannot describe a valid run."""


class DataMissingError(McmcCoordError, FileNotFoundError):
    """A dataset or one of its files is not where the data root says it should be."""


class DataFileError(McmcCoordError, ValueError):
    """A data file is missing, malformed, or lacks what was asked of it."""


class PrepareError(McmcCoordError, ValueError):
    """The trial cannot be prepared as configured."""


class ModelSetupError(PrepareError):
    """The OpenSim model cannot be set up as the configuration asks."""


class PreparedTrialError(McmcCoordError, ValueError):
    """A prepared trial on disk is missing, damaged, or of another format version."""


class SolveError(McmcCoordError, ValueError):
    """A static-optimisation problem is posed wrongly (shapes, weights, bounds)."""


class SamplerError(McmcCoordError, ValueError):
    """A sampler cannot produce the requested weights."""


class RunError(McmcCoordError, ValueError):
    """A run cannot start or continue as asked; nothing has been changed."""


class MainGuardError(RunError, SystemExit):
    """``executor="local"`` called from a script's top level without the main guard: its worker
    processes would re-run the script. A usage error, so exit status 2: also a SystemExit whose
    code is 2, so that, uncaught at a script's top level, it ends the script with status 2 and
    no traceback (still caught by ``except McmcCoordError``). Python prints nothing for an
    integer code, so the line is written to stderr where it is raised (``report``)."""

    def __init__(self, message: str):
        super().__init__(message)
        self.code = 2

    def report(self) -> "MainGuardError":
        """Write the one line to stderr; returns the error, to raise it."""
        import sys

        print(self.args[0], file=sys.stderr)
        return self
