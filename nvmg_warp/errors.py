"""Exception hierarchy. Every error the library raises on bad input derives from :class:`NvmgError`.

The CLI turns an ``NvmgError`` into one line on stderr and exit code 2.
"""

from __future__ import annotations


class NvmgError(Exception):
    """Base class of every nvmg-warp error that reports bad input or an impossible request."""


class InvalidMeshError(NvmgError, ValueError):
    """A mesh (surface or tetrahedral) is malformed: wrong shape/dtype, NaN, bad indices, empty, ..."""


class InvalidVoxelError(NvmgError, ValueError):
    """An occupancy grid is malformed (wrong shape, empty, non-finite, unreadable file)."""


class InvertedTetError(InvalidMeshError):
    """One or more tetrahedra have non-positive signed volume.

    Attributes:
        indices: Indices of the offending tetrahedra, shape (k,), int64.
    """

    def __init__(self, message: str, indices=None):
        super().__init__(message)
        self.indices = indices


class ExportError(NvmgError):
    """A file could not be written, or the written file failed its read-back check."""


class CheckpointError(NvmgError):
    """A model checkpoint is missing, corrupt, or does not match the model it is loaded into."""


class ConfigError(NvmgError, ValueError):
    """A configuration value or file is invalid."""


class EvalInputError(NvmgError, ValueError):
    """Bad input to an evaluation (missing folder, nothing to evaluate, unreadable report)."""


class PartsDroppedWarning(UserWarning):
    """A simulation body kept only the largest face-connected part of its mesh (the rest is not in it).

    The CLI prints its own line for it (and silences this warning); library callers see it through
    :mod:`warnings`, and the counts in the body's ``quality["preparation"]``.
    """
