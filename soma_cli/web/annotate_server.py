"""The local web server of `soma annotate --serve` (standard library only).

Routes
    GET  /                 the annotation page (static/annotate.html)
    GET  /static/NAME      the page's script and style sheet: only files shipped in static/, by exact name
    GET  /atlas            the atlas image
    GET  /api/state        the current state as JSON (the backend's `state()`)
    POST /api/save         body {"manual": [...]}: validated and written by the backend's `save(body)`;
                           200 {"ok": true, "state": ...} or 422 {"ok": false, "errors": ["..."]}
    POST /api/finish       as /api/save, then the server stops (so does /api/save with `once`)

The server only moves bytes and checks the HTTP layer; what a body means and where it is written is
the backend's (soma_cli.commands.annotate). Defences of a server that can write a file:
- bound to 127.0.0.1 unless the caller asks for another address;
- bodies of at most MAX_BODY_BYTES (413 beyond, the body is not read), JSON only (415 otherwise, which
  also makes a cross-site form post impossible: a JSON post from another origin needs a CORS preflight
  this server never grants), NaN and Infinity refused;
- on a loopback address, requests must name it in their Host header (403 otherwise), so a web page
  whose host name resolves to 127.0.0.1 (DNS rebinding) cannot read the state or save; an Origin
  header, when sent, must be the server's own;
- static files are served from a fixed list of names, so no path can leave the static folder.
"""

from __future__ import annotations

import errno
import ipaddress
import json
import socket
import threading
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Callable
from urllib.parse import unquote, urlsplit

from soma_cli.errors import InputError, SomaError

MAX_BODY_BYTES = 1 << 20
MAX_DRAIN_BYTES = 16 << 20  # an oversized body up to this size is read and dropped, so its client sees the 413
STATIC_DIR = Path(__file__).resolve().parent / "static"
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml"}
PAGE = "annotate.html"
CONTENT_SECURITY_POLICY = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; "
                           "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


@dataclass(frozen=True)
class AnnotatorBackend:
    """What the server serves. state() -> JSON-able dict; save(body) -> new state dict, raising
    InputError with a one-line reason when the body is refused; atlas_image: the image bytes, atlas_type
    their MIME type."""

    state: Callable[[], dict]
    save: Callable[[object], dict]
    atlas_image: bytes
    atlas_type: str


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost'."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def static_files() -> dict[str, Path]:
    """The files the page may fetch: name -> path, plain files directly in STATIC_DIR."""
    return {p.name: p for p in STATIC_DIR.iterdir() if p.is_file() and not p.name.startswith(".")}


class AnnotatorServer(ThreadingHTTPServer):
    """A ThreadingHTTPServer holding the backend. `finished` is set when a Finish (or, with `once`, a
    save) succeeded; serve_forever then returns."""

    daemon_threads = True
    allow_reuse_address = False  # two servers on one port must fail, not share it

    def __init__(self, address, backend: AnnotatorBackend, once: bool = False, family=socket.AF_INET):
        self.address_family = family
        super().__init__(address, AnnotatorHandler)
        self.backend = backend
        self.once = once
        self.finished = threading.Event()
        self.static = static_files()
        host, port = self.server_address[:2]
        self.loopback = is_loopback(host)
        shown = f"[{host}]" if ":" in host else host
        self.url = f"http://{shown}:{port}/"
        self.allowed_hosts = {f"{name}:{port}" for name in ("127.0.0.1", "localhost", "[::1]", shown)}

    def finish_and_stop(self) -> None:
        """Stop serving (from a request thread: shutdown() waits for serve_forever, which runs elsewhere)."""
        self.finished.set()
        threading.Thread(target=self.shutdown, daemon=True).start()


def make_server(backend: AnnotatorBackend, host: str = "127.0.0.1", port: int = 0, once: bool = False) -> AnnotatorServer:
    """Bind the server (not serving yet). InputError when the address cannot be used."""
    try:
        family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
        return AnnotatorServer((host.strip("[]"), port), backend, once, family)
    except socket.gaierror:
        raise InputError(f"--host {host}: not an address of this machine") from None
    except OSError as error:
        if error.errno == errno.EADDRINUSE:
            raise InputError(f"--port {port}: already in use; choose another port or 0 for a free one") from None
        raise InputError(f"cannot listen on {host}:{port}: {error.strerror or error}") from None


class AnnotatorHandler(BaseHTTPRequestHandler):
    server: AnnotatorServer
    server_version = "soma-annotate"
    sys_version = ""
    timeout = 30  # seconds: a client that stops sending (a body shorter than its Content-Length) is dropped

    # --- plumbing

    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        from soma_cli.runtime import log

        log.detail("annotate server: " + format % args)

    def _send(self, status: int, body: bytes, content_type: str, extra: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("X-Frame-Options", "DENY")
        for key, value in (extra or {}).items():
            self.send_header(key, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)
        self.wfile.flush()

    def _json(self, status: int, record: dict) -> None:
        self._send(status, json.dumps(record, allow_nan=False).encode(), "application/json")

    def _error(self, status: int, message: str) -> None:
        self._json(status, {"ok": False, "errors": [message]})

    def _host_ok(self) -> bool:
        if not self.server.loopback:
            return True
        host = (self.headers.get("Host") or "").lower()
        if host not in self.server.allowed_hosts:
            self._error(HTTPStatus.FORBIDDEN, f"Host {host!r} is not this server's address {self.server.url}")
            return False
        origin = self.headers.get("Origin")
        if origin is not None and origin.lower() != f"http://{host}":
            self._error(HTTPStatus.FORBIDDEN, f"requests from {origin!r} are refused")
            return False
        return True

    # --- GET

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        if not self._host_ok():
            return
        path = urlsplit(self.path).path
        if path in ("/", "/index.html"):
            return self._static(PAGE)
        if path.startswith("/static/"):
            return self._static(unquote(path[len("/static/"):]))
        if path == "/atlas":
            return self._send(HTTPStatus.OK, self.server.backend.atlas_image, self.server.backend.atlas_type)
        if path == "/api/state":
            return self._json(HTTPStatus.OK, self.server.backend.state())
        self._error(HTTPStatus.NOT_FOUND, f"no such page: {path}")

    do_HEAD = do_GET

    def _static(self, name: str) -> None:
        file = self.server.static.get(name)
        content_type = CONTENT_TYPES.get(Path(name).suffix) if file is not None else None
        if content_type is None:
            return self._error(HTTPStatus.NOT_FOUND, "no such file")
        extra = {"Content-Security-Policy": CONTENT_SECURITY_POLICY} if name.endswith(".html") else None
        self._send(HTTPStatus.OK, file.read_bytes(), content_type, extra)

    # --- POST

    def do_POST(self) -> None:  # noqa: N802
        if not self._host_ok():
            return
        path = urlsplit(self.path).path
        if path not in ("/api/save", "/api/finish"):
            return self._error(HTTPStatus.NOT_FOUND, f"no such endpoint: {path}")
        body = self._read_json()
        if body is None:
            return
        if self.server.finished.is_set():
            return self._error(HTTPStatus.CONFLICT, "the server is stopping; nothing more is saved")
        try:
            state = self.server.backend.save(body)
        except SomaError as error:
            return self._error(HTTPStatus.UNPROCESSABLE_ENTITY, str(error))
        self._json(HTTPStatus.OK, {"ok": True, "state": state, "stopping": path == "/api/finish" or self.server.once})
        if path == "/api/finish" or self.server.once:
            self.server.finish_and_stop()

    def _read_json(self):
        """The request body as JSON, or None after answering with the error."""
        self.close_connection = True  # a refused body is never read: the connection cannot be reused
        content_type = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if content_type != "application/json":
            self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send the body as application/json")
            return None
        length = (self.headers.get("Content-Length") or "").strip()
        # ASCII digits only: str.isdigit() also accepts digits such as '²' that int() refuses
        if not (length.isascii() and length.isdigit()):
            self._error(HTTPStatus.LENGTH_REQUIRED, "a Content-Length header (a number of bytes) is required")
            return None
        size = int(length) if len(length) <= 18 else MAX_DRAIN_BYTES + 1  # int() of 4300+ digits raises
        if size > MAX_BODY_BYTES:
            shown = f"{size} bytes" if len(length) <= 18 else "a number of bytes too large to show"
            self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                        f"the body is {shown}; at most {MAX_BODY_BYTES} are accepted")
            self._drop_body(min(size, MAX_DRAIN_BYTES))
            return None
        raw = self.rfile.read(size)
        try:
            return json.loads(raw.decode("utf-8"), parse_constant=_refuse_constant)
        except (UnicodeDecodeError, ValueError, RecursionError) as error:
            self._error(HTTPStatus.BAD_REQUEST, f"the body is not valid JSON: {error}")
            return None


    def _drop_body(self, length: int) -> None:
        """Read and forget up to `length` bytes of a refused body: a client still sending it would get a
        reset connection instead of the answer if the socket closed with unread data."""
        self.connection.settimeout(2.0)
        try:
            while length > 0:
                chunk = self.rfile.read(min(length, 1 << 16))
                if not chunk:
                    break
                length -= len(chunk)
        except OSError:
            pass


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a finite number")
