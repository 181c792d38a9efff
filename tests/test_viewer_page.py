"""The offline viewer page, against a real HTTP upstream standing in for Rerun's page server."""

from __future__ import annotations

import http.server
import threading
import urllib.request

import pytest

from skyherd.deploy.launcher import free_port
from skyherd.services.viewer_page import GUARD, PageServer, offline_page

PAGE = """<!doctype html><html><head>
<link rel="preconnect" href="https://fonts.googleapis.com" />
<link
  href="https://fonts.googleapis.com/css2?family=Inter&display=swap"
  rel="stylesheet"
/>
<title>Rerun Viewer</title></head><body><script src="re_viewer.js"></script></body></html>"""


def test_the_page_loses_its_font_links_and_gains_the_guard_first():
    page = offline_page(PAGE)
    assert "fonts.googleapis.com" not in page and "<title>Rerun Viewer</title>" in page
    assert page.index(GUARD) < page.index("re_viewer.js")
    with pytest.raises(ValueError, match="no <head>"):
        offline_page("<html>not the viewer</html>")


@pytest.fixture
def upstream():
    hits: list[str] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            hits.append(self.path)
            if self.path == "/missing":
                self.send_error(404)
                return
            body = PAGE.encode() if self.path.split("?")[0] in ("/", "/index.html") else b"\0wasm" * 1000
            self.send_response(200)
            self.send_header("Content-Type", "text/html" if body.startswith(b"<") else "application/wasm")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}", hits
    server.shutdown()
    server.server_close()


def test_the_server_rewrites_the_page_and_passes_and_keeps_the_rest(upstream):
    url, hits = upstream
    page_server = PageServer(url, free_port())
    threading.Thread(target=page_server.serve, daemon=True).start()
    here = f"http://127.0.0.1:{page_server.httpd.server_address[1]}"
    try:
        with urllib.request.urlopen(here + "/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A1%2Fproxy") as resp:
            page = resp.read().decode()
        assert "fonts.googleapis.com" not in page and GUARD in page
        for _ in range(3):
            with urllib.request.urlopen(here + "/re_viewer_bg.wasm") as resp:
                assert resp.headers["Content-Type"] == "application/wasm" and len(resp.read()) == 5000
        assert hits.count("/re_viewer_bg.wasm") == 1  # read once, kept
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(here + "/missing")
        assert err.value.code == 404
    finally:
        page_server.close()
