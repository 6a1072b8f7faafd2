"""Who may click: the console's token.

Like the service, the console binds 127.0.0.1 unless told otherwise; on a host reachable from
other machines it needs ``$ROPECPD_TOKEN``, and each browser must enter it (a modal on connect)
before its clicks are obeyed. Without a token every browser may click.
"""

from __future__ import annotations

import os
import secrets
from typing import Any

import viser

from server.settings import TOKEN_ENV, is_loopback


def console_token(host: str) -> str:
    """The token browsers must enter for a console on ``host`` ('' on loopback without
    ``$ROPECPD_TOKEN``); raises ``ValueError`` for a host beyond loopback without one."""
    token = os.environ.get(TOKEN_ENV, "")
    if not is_loopback(host) and not token:
        raise ValueError(
            f"host {host!r} is reachable from other machines: set {TOKEN_ENV}, or bind 127.0.0.1"
        )
    return token


class Auth:
    """The browsers that entered the token (every browser when ``token`` is '')."""

    def __init__(self, token: str):
        self.token = token
        self.authorized: set[int] = set()
        """viser client ids that entered the token."""

    def greet(self, client: viser.ClientHandle) -> None:
        """A browser connected: let it in, or ask it for the token."""
        if not self.token:
            self.authorized.add(client.client_id)
            return
        with client.gui.add_modal("Token required") as modal:
            client.gui.add_markdown(f"This console listens beyond this machine: enter `${TOKEN_ENV}`.")
            entry = client.gui.add_text("Token", initial_value="")
            go = client.gui.add_button("Unlock")

            @go.on_click
            def _(_: Any) -> None:
                if self.unlock(client, entry.value):
                    modal.close()
                else:
                    client.add_notification(
                        "Wrong token", "The console stays locked.", color="red", auto_close_seconds=4
                    )

    def unlock(self, client: viser.ClientHandle, entered: str) -> bool:
        """Let the browser in when ``entered`` is the token (compared in constant time)."""
        if secrets.compare_digest(entered.encode(), self.token.encode()):
            self.authorized.add(client.client_id)
            return True
        return False

    def allowed(self, client: viser.ClientHandle | None) -> bool:
        """Whether this browser's click counts; a locked browser is told so."""
        if not self.token:
            return True
        if client is not None and client.client_id in self.authorized:
            return True
        if client is not None:
            client.add_notification("Locked", f"Enter ${TOKEN_ENV} first.", color="red", auto_close_seconds=4)
        return False
