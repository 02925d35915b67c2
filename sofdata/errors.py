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


class BudgetError(SourceError):
    """An input claims more than the memory budget allows (a frame's pixels, an array's bytes): refused before
    anything is decoded or allocated. An error of that one item: the batch goes on."""

    @classmethod
    def pixels(cls, what: str, height: int, width: int, limit: int) -> "BudgetError":
        """The one wording of a frame over ``--max-frame-pixels`` (images, raw messages, video streams)."""
        def px(n: int) -> str:
            return f"{n / 1e6:.1f} Mpx" if n >= 100_000 else f"{n} px"

        return cls(f"{what}: claims {width}x{height} pixels ({px(height * width)}), above the limit of {px(limit)} "
                   "(--max-frame-pixels); not decoded")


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


def item_label(path: str, key: str = "") -> str:
    """How an item is named in its line: the file, and the episode inside it when it has a key
    (``data.hdf5 [demo_3]``); never an empty ``[]``."""
    return f"{path} [{key}]" if key else str(path)


def item_line(label: str, why: str) -> str:
    """THE formatter of an item's one line: ``"<label>: <why>"``, each thing said once.

    A ``why`` that already starts with the label is not prefixed again; one that names a file under the
    label's path leads with that file's path (relative to the label where the label names an episode); a segment repeated from the one before it (``episode e1: episode
    e1: ...``, ``im_1.jpg (frame 1): im_1.jpg: ...``) is dropped; the line is cut at ``MAX_REASON`` more
    characters than the label.
    """
    label, why = str(label), " ".join(str(why).split())
    base = label.split(" [", 1)[0]
    if why.startswith(f"{label}:"):
        why = why[len(label) + 1 :].lstrip()
    elif base and why.startswith(base.rstrip("/") + "/"):
        if label == base:  # the reason names a file inside the item: that path leads the line
            label, _, why = why.partition(": ")
            base = label
        else:
            why = why[len(base.rstrip("/")) + 1 :]
    kept = [label]
    for part in why.split(": "):
        prev = kept[-1]
        if part == prev or part in (label, base) or (part and " " not in part and len(part) < 120 and part in prev
                                                      and ("." in part or "/" in part)):
            continue
        kept.append(part)
    why = ": ".join(kept[1:]) or "failed"
    if len(why) > MAX_REASON:
        why = why[: MAX_REASON - 3] + "..."
    return f"{label}: {why}"


def item_error(label: str, err: BaseException) -> str:
    """``item_line(label, reason(err))``: an item's error as its one line."""
    return item_line(label, reason(err))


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
