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
