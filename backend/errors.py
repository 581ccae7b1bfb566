"""The project's single exception root and its per-area subclasses.

Library code raises these; only the edges (``api/`` and the CLI) translate them into HTTP problems or exit
codes.
"""

from __future__ import annotations


class PosegraphError(Exception):
    """Root of every error posegraphd raises on purpose.

    ``code`` is a stable machine-readable identifier; ``field`` names the offending input (a dotted or
    indexed path such as ``factors[3].covariance``) when one is to blame.
    """

    code = "posegraph_error"

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class InputError(PosegraphError, ValueError):
    """Input that breaks a documented convention (non-unit quaternion, non-SPD covariance, bad key...).

    Also a ``ValueError`` so that pydantic validators report it as a field error with its message.
    """

    code = "invalid_input"


class InvalidJsonError(InputError):
    """A request body that is not JSON at all."""

    code = "invalid_json"


class FormatError(InputError):
    """A file that does not follow the format it claims to be in."""

    code = "invalid_format"


class UnknownKeyError(InputError):
    """A factor names a pose that neither exists nor is created earlier in the same batch."""

    code = "unknown_key"


class NotAnchoredError(InputError):
    """A robot's first pose is neither anchored by a prior nor connected to an existing pose."""

    code = "not_anchored"


class ConflictError(PosegraphError):
    """A factor id that was already applied with different content, or a session that already exists."""

    code = "conflict"


class NotFoundError(PosegraphError):
    """A session, pose, robot or factor id that does not exist."""

    code = "not_found"


class OptimizationError(PosegraphError):
    """GTSAM failed on a batch; the session was restored to its state before the batch."""

    code = "optimization_failed"


class StorageError(PosegraphError):
    """The durable log could not be read or written."""

    code = "storage_error"


class DatasetUnavailableError(PosegraphError):
    """A catalogue dataset whose files are not on this machine."""

    code = "dataset_unavailable"
