"""The service's /docs and /redoc render in a browser with no network beyond the service itself."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator

import pytest
import uvicorn

from server.app import create_app
from server.settings import Settings
from tests.netutil import free_port

CHROMIUM = os.environ.get("ROPECPD_CHROMIUM", "/usr/bin/chromium")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"no Chromium at {CHROMIUM}"),
]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = free_port()
    settings = Settings.from_env(port=port, recordings_dir=tmp_path_factory.mktemp("rec"))
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="error")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    end = time.monotonic() + 30
    while not server.started and time.monotonic() < end:
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(10)


@pytest.mark.parametrize(("page", "title"), [("/docs", ".swagger-ui .info .title"), ("/redoc", "h1")])
def test_api_docs_render_offline(service: str, page: str, title: str) -> None:
    from playwright.sync_api import sync_playwright

    elsewhere: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--disable-background-networking", "--disable-component-update"],
        )
        try:
            page_ = browser.new_page()

            def route(r):  # the machine has no way out: anything not ours fails, as it would there
                if r.request.url.startswith(service):
                    r.continue_()
                else:
                    elsewhere.append((r.request.resource_type, r.request.url))
                    r.abort()

            page_.route("**/*", route)
            page_.goto(service + page)
            page_.wait_for_selector(title, timeout=30_000)
            assert "RopeCPD" in page_.inner_text(title)
            assert "/tasks/{task}/plan" in page_.content()  # the operations are listed
        finally:
            browser.close()
    # nothing goes elsewhere (ReDoc's footer logo, from its maker's site, is refused by the page)
    assert elsewhere == []
