"""Errors a user can meet. Each message is one line that names the file or stage and the problem."""


def one_line(err: BaseException) -> str:
    """An exception's message on one line (whitespace runs collapsed), or its type's name."""
    return " ".join(str(err).split()) or type(err).__name__


class CpdError(Exception):
    """Base class: the CLI prints ``error: <message>`` and exits 1; the GUI shows a notification."""


class ScanLoadError(CpdError):
    """A scan file cannot be read: ``ScanLoadError(f"{path}: no x/y/z fields")``."""


class TemplateError(CpdError):
    """A fastener template directory is missing or malformed."""


class StageError(CpdError):
    """A pipeline stage cannot run on its input (names the stage and the reason)."""

    def __init__(self, stage: str, reason: str) -> None:
        super().__init__(f"{stage}: {reason}")
        self.stage = stage
        self.reason = reason


class EmptyCropError(StageError):
    """The crop boxes left too few rod points."""


class RegistrationFailed(StageError):
    """ICP of the bolt template did not reach the configured fitness / RMSE."""


class StoreError(CpdError):
    """The workspace database cannot be opened, migrated or written."""


class ModelError(CpdError):
    """A model file is missing, corrupt, or was trained for another pipeline config."""


class NotFittedError(ModelError, ValueError):
    """``predict`` was called before ``fit`` or ``load``."""
