"""The error raised for data that breaks the EgoX contract, locating the problem by file, episode, frame and field."""

from __future__ import annotations


class EgoXDataError(ValueError):
    """Bad EgoX data. The message names where: file, episode, frame and field, whichever are known."""

    def __init__(
        self,
        message: str,
        *,
        field: str | None = None,
        frame: int | None = None,
        episode: int | None = None,
        file: str | None = None,
    ) -> None:
        self.field, self.frame, self.episode, self.file = field, frame, episode, file
        self.reason = message
        where = ", ".join(
            f"{name} {value}"
            for name, value in (("file", file), ("episode", episode), ("frame", frame), ("field", field))
            if value is not None
        )
        super().__init__(f"{where}: {message}" if where else message)
