"""The drive layer's one exception."""

from __future__ import annotations


class DriveError(Exception):
    """A drive could not be brought up or operated; the message names node and cause."""

    def __init__(self, node: int, message: str) -> None:
        super().__init__(f"node {node}: {message}")
        self.node = node
