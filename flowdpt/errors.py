"""Exceptions whose messages name what was wrong and what was expected."""


class FlowDPTError(Exception):
    """Base class: the CLI prints these as one clean line and exits non-zero."""


class UnknownTaskError(FlowDPTError, KeyError):
    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class MissingExtraError(FlowDPTError, ImportError):
    pass


class DatasetError(FlowDPTError, ValueError):
    pass


class ConfigError(FlowDPTError, ValueError):
    """A setting outside its range: a ValueError to the API, one line to the CLI."""


def first_line(e: BaseException, limit: int = 200) -> str:
    """The first line of an exception's message (its type's name when it has none), for one-line errors."""
    text = str(e).strip()
    return text.splitlines()[0][:limit] if text else type(e).__name__


def describe(e: BaseException, limit: int = 200) -> str:
    """``Type: first line`` of an exception (the type alone when it has no message)."""
    return f"{type(e).__name__}: {first_line(e, limit)}" if str(e).strip() else type(e).__name__
