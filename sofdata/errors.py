"""One error root for everything a user can cause.

Messages name the path, the expected and actual value, and what to try next.
The CLI turns any ``SofdataError`` into a one-line ``ERROR: ...`` and exit 1.
"""


class SofdataError(Exception):
    """Base class of every user-facing error."""


class StoreError(SofdataError):
    """The store on disk is missing, of an unknown version, or inconsistent."""


class SourceError(SofdataError):
    """An input file cannot be read as the format it claims to be."""


class ProductError(SofdataError):
    """A flow or skill version is missing or ambiguous."""


class ConfigError(SofdataError):
    """A configuration value or pipeline file is invalid."""


class UnsafeInputError(SofdataError):
    """An untrusted file asked for something we refuse to do (e.g. a pickle importing code)."""


class DamagedDataError(StoreError, ValueError):
    """A committed array of the store is missing a chunk, fails its checksum or cannot be decoded.

    Also a ``ValueError`` so that every per-item loop that already fails one item on bad values
    fails the damaged item the same way and goes on. ``sofdata verify --repair`` removes it.
    """
