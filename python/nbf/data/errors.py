"""The one error type the data code raises for bad input files."""

from __future__ import annotations

from ..errors import NBFError


class DataFormatError(NBFError):
    """A dataset file is missing, unreadable or inconsistent. The message names the file and,
    where it applies, the key or sample at fault."""
