"""One error root for everything a user can cause.

Messages name the path, the expected and actual value, and what to try next.
The CLI turns any ``SofdataError`` into a one-line ``ERROR: ...`` and exit 1; any other error of one
item (file, episode) is made one line by ``isolate`` below, and of a whole command by the CLI's error mapper.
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
# --- per-item isolation: one bad item is one line, never the end of its batch ---------------

#: Errors that end a run instead of one item: the user's interrupt, the interpreter's exit, no memory.
FATAL = (KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError)

MAX_REASON = 300


def is_item_error(err: BaseException) -> bool:
    """True for an error of one item (any ``Exception`` but ``MemoryError``): the batch goes on."""
    return isinstance(err, Exception) and not isinstance(err, FATAL)


def reason(err: BaseException) -> str:
    """The error as one line: its message's first line, prefixed by the type for errors that are not
    sofdata's own (``OSError: ...``, ``KeyError: 'obs'``), cut at ``MAX_REASON`` characters."""
    text = str(err).strip()
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    if not isinstance(err, SofdataError):
        name = type(err).__name__
        first = f"{name}: {first}" if first else name
    elif not first:
        first = type(err).__name__
    return first if len(first) <= MAX_REASON else first[: MAX_REASON - 3] + "..."


def item_error(label: str, err: BaseException) -> str:
    """``"<label>: <reason>"``; a reason that already names the item ("episode e1: ...") is not prefixed twice."""
    why = reason(err)
    return why if why.startswith(f"{label}:") else f"{label}: {why}"


class isolate:
    """``with isolate(errors, "episode e1"): work()`` -- an item error inside becomes the line
    ``"episode e1: <reason>"`` appended to ``errors`` (and ``self.error``) and is swallowed; fatal
    errors (``FATAL``) go through. The traceback goes to the ``sofdata`` logger at DEBUG level (shown
    with the CLI's ``--debug``). The one mechanism behind every stage's per-item loop."""

    def __init__(self, errors: list[str] | None, label: str) -> None:
        self.errors = errors
        self.label = label
        self.error: str | None = None

    def __enter__(self) -> "isolate":  # noqa: PYI034
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc is None or not is_item_error(exc):
            return False
        import logging

        logging.getLogger("sofdata").debug("%s failed", self.label, exc_info=(exc_type, exc, tb))
        self.error = item_error(self.label, exc)
        if self.errors is not None:
            self.errors.append(self.error)
        return True
