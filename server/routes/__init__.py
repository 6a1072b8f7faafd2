"""HTTP and WebSocket routes, one module per resource; each only parses, calls and shapes."""

from typing import Any

from ..models import ErrorOut


def errors(described: dict[int, str]) -> dict[int | str, dict[str, Any]]:
    """FastAPI ``responses`` for a route's error codes: each an ``ErrorOut`` with what it means."""
    return {code: {"model": ErrorOut, "description": text} for code, text in described.items()}
