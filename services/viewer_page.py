"""``skyherd viewer-page``: Rerun's web viewer, served so that the page never reaches off the machine.

Rerun's bundled web viewer asks the internet for four things as it starts: Google's web fonts
(``fonts.googleapis.com``), GitHub's latest-release API (a version check), Rerun's analytics
(``tel.rerun.io``) and its examples manifest (``app.rerun.io``). On a lab network without
internet (and in CI) each is a console error, and one failed fetch surfaces as a "Data source
failed: ... network error" toast over the views. Analytics from a robot lab is unwanted anyway.

This process runs ``rerun --serve-web`` (the gRPC proxy the services stream to, and the
viewer's files) with its page on a private port, and serves the page in front of it: the font
links removed (they only style the loading text; the viewer draws its own UI font) and a small
guard, first in the page, that answers any request for another host at once (an empty ``204``;
an empty list for the examples manifest) instead of letting it fail. Every other file is passed through unchanged, read once and
kept (the 43 MB wasm is not fetched again per page load).
"""

from __future__ import annotations

import argparse
import http.server
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

from .runtime import log, setup_logging

# Requests the page makes for hosts other than this one never leave it: answered 204 at once.
GUARD = """<script>
  // skyherd: this page stays on this machine (services/viewer_page.py).
  (function () {
    const here = new Set([location.hostname, "127.0.0.1", "localhost", "[::1]"]);
    const local = (u) => { try { return here.has(new URL(u, location.href).hostname); } catch (e) { return true; } };
    const fetchHere = window.fetch.bind(window);
    window.fetch = function (input, init) {
      const url = typeof input === "string" ? input : (input && input.url) || String(input);
      if (local(url)) return fetchHere(input, init);
      // The welcome screen's examples: none, rather than a manifest that fails to parse.
      const body = url.endsWith("examples_manifest.json") ? "[]" : null;
      return Promise.resolve(new Response(body, { status: body ? 200 : 204 }));
    };
  })();
</script>"""
_FONT_LINKS = re.compile(r"<link\b[^>]*fonts\.(?:googleapis|gstatic)\.com[^>]*>\s*", re.S)


def offline_page(html: str) -> str:
    """Rerun's index page without its font links and with the guard as the head's first script.
    Raises ValueError when the page has no ``<head>`` (an upstream this code does not know)."""
    if "<head>" not in html:
        raise ValueError("the viewer page has no <head>: not a page this version of skyherd knows")
    return _FONT_LINKS.sub("", html).replace("<head>", "<head>\n" + GUARD, 1)


class PageServer:
    """Serves ``upstream`` (Rerun's web-viewer server) with the page made offline."""

    def __init__(self, upstream: str, port: int, host: str = "127.0.0.1"):
        self.upstream = upstream.rstrip("/")
        self._files: dict[str, tuple[int, str, bytes]] = {}
        self._lock = threading.Lock()
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 (the stdlib's name)
                status, ctype, body = server.get(self.path)
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store" if self.path.split("?")[0] in ("/", "/index.html")
                                 else "max-age=3600")
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, fmt, *args):  # one line per file is noise: errors only
                if not args or not str(args[1]).startswith(("2", "3")):
                    log.warning("viewer-page: " + fmt, *args)

        self.httpd = http.server.ThreadingHTTPServer((host, port), Handler)

    def get(self, path: str) -> tuple[int, str, bytes]:
        """(status, content type, body) of ``path``: the page made offline, anything else as
        upstream serves it (kept once read successfully)."""
        name = path.split("?", 1)[0].split("#", 1)[0] or "/"
        page = name in ("/", "/index.html")
        with self._lock:
            hit = None if page else self._files.get(name)
        if hit is not None:
            return hit
        try:
            with urllib.request.urlopen(self.upstream + name, timeout=30) as resp:
                status, ctype, body = resp.status, resp.headers.get("Content-Type", "application/octet-stream"), resp.read()
        except urllib.error.HTTPError as exc:
            return exc.code, "text/plain", f"{exc.code} from the viewer: {name}".encode()
        except OSError as exc:
            return 502, "text/plain", f"the Rerun viewer server at {self.upstream} did not answer: {exc}".encode()
        if page:
            try:
                body = offline_page(body.decode("utf-8")).encode("utf-8")
            except ValueError as exc:
                log.warning("viewer-page: %s; serving it unchanged", exc)
            return status, ctype, body
        with self._lock:
            self._files[name] = (status, ctype, body)
        return status, ctype, body

    def serve(self) -> None:
        self.httpd.serve_forever(poll_interval=0.5)

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def _wait_for(url: str, proc: subprocess.Popen, wait_s: float = 30.0) -> None:
    end = time.monotonic() + wait_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            if proc.poll() is not None:
                raise SystemExit(f"skyherd viewer-page: `rerun --serve-web` exited ({proc.returncode})") from None
            if time.monotonic() > end:
                raise SystemExit(f"skyherd viewer-page: the Rerun viewer server did not come up at {url}") from None
            time.sleep(0.2)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd viewer-page", description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, required=True, help="where the page is served (127.0.0.1)")
    parser.add_argument("--grpc-port", type=int, required=True, help="the gRPC proxy the services stream to")
    parser.add_argument("--upstream-port", type=int, default=0,
                        help="Rerun's own page server (private; default: a free port)")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    from .runtime import free_port
    from .telemetry import rerun_command

    args = args or build_parser().parse_args(argv)
    setup_logging("info")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # stop the viewer server with us
    upstream_port = args.upstream_port or free_port()
    # Its own process group: `python -m rerun` runs the viewer binary as a child, and both must
    # go when this process does (a terminated wrapper alone leaves the binary spinning).
    proc = subprocess.Popen(rerun_command("--serve-web", "--bind", "127.0.0.1", "--port", str(args.grpc_port),
                                          "--web-viewer-port", str(upstream_port)), start_new_session=True)
    try:
        upstream = f"http://127.0.0.1:{upstream_port}"
        _wait_for(upstream + "/", proc)
        server = PageServer(upstream, args.port)
        log.info("viewer-page: http://127.0.0.1:%d/ (Rerun's viewer behind it on %d, gRPC %d)", args.port,
                 upstream_port, args.grpc_port)
        threading.Thread(target=lambda: (proc.wait(), server.httpd.shutdown()), daemon=True).start()
        server.serve()  # until the viewer server exits, or a signal stops us
        return proc.returncode or 0
    finally:
        _stop_group(proc)


def _stop_group(proc: subprocess.Popen) -> None:
    for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            # the wrapper is gone; give the binary in its group the same signal's chance
            time.sleep(0.2)
        except subprocess.TimeoutExpired:
            continue


if __name__ == "__main__":
    sys.exit(main())
