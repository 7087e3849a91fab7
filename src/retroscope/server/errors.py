"""The server's one error: what a route answers when the instrument cannot honour a request."""

from __future__ import annotations


class ServerError(Exception):
    """A request the instrument cannot honour: HTTP status, a message naming the field, the field."""

    def __init__(self, status: int, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.field = field
