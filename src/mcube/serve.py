"""The local web server behind `mcube view` (tornado; the payloads come from :mod:`mcube.render.view`).

Security model (README, "mcube view")
-------------------------------------
* Bound to 127.0.0.1 unless ``--host`` says otherwise (with a warning).
* Every request needs the access token: ``?token=`` on the first page load
  (answered with an HttpOnly, SameSite=Strict cookie named after the port, and
  a redirect that takes the token out of the address bar), then that cookie
  or an ``X-Mcube-Token`` header. Compared in constant time.
* DNS rebinding and cross-site requests: the ``Host`` header must be
  ``127.0.0.1:PORT``, ``localhost:PORT`` or ``[::1]:PORT`` (or the ``--host``
  given), and an ``Origin`` header, when present, that same origin.
  Everything else gets 403 before any work is done.
* The file system: the page's static files are read into memory at start from
  the package and served by name from that table; no request names a path.
  Exports go into ``--export-dir`` under names the server makes.
* Logs: method, path and status only (no query strings, so no token or iso
  values; nothing from the input's headers). The page shows the input's file or
  folder name, as reports do, and no DICOM attribute.
"""
from __future__ import annotations

import asyncio
import hmac
import html
import json
import logging
import secrets
import signal
import socket
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from importlib import resources
from pathlib import Path

from .errors import McubeError, OutputError, UsageError

log = logging.getLogger("mcube")

#: Static files of the page: name -> content type. Only these are ever served.
STATIC = {
    "view.js": "text/javascript; charset=utf-8",
    "view.css": "text/css; charset=utf-8",
    "three-bundle.min.js": "text/javascript; charset=utf-8",
    "LICENSE.three.txt": "text/plain; charset=utf-8",
}
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; connect-src 'self'; "
       "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
LOOPBACK = ("127.0.0.1", "localhost", "[::1]")
WILDCARD = ("0.0.0.0", "::", "")


def _bracket(host: str) -> str:
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def _own_names() -> set[str]:
    names = {socket.gethostname(), socket.getfqdn()}
    try:
        names |= {info[4][0] for info in socket.getaddrinfo(socket.gethostname(), None)}
    except OSError:
        pass
    return names


def _static_files() -> dict[str, bytes]:
    """The page's files from the package (``mcube/render/view_static``), read once."""
    root = resources.files("mcube.render").joinpath("view_static")
    files = {"index.html": root.joinpath("index.html").read_bytes()}
    for name in STATIC:
        sub = root.joinpath("vendor", name) if name in ("three-bundle.min.js", "LICENSE.three.txt") \
            else root.joinpath(name)
        files[name] = sub.read_bytes()
    return files


class ViewApp:
    """State shared by the handlers: the model, the token, allowed hosts, the workers."""

    def __init__(self, model, *, token: str, export_dir: Path, host: str, port: int):
        self.model = model
        self.token = token
        self.export_dir = export_dir
        self.port = port
        self.cookie = f"mcube_view_{port}"
        names = set(LOOPBACK) | {_bracket(host)}
        if host in WILDCARD:  # every name and address of this machine may be asked for
            names |= {_bracket(n) for n in _own_names()}
        self.hosts = {f"{h}:{port}" for h in names}
        self.origins = {f"http://{h}" for h in self.hosts}
        self.files = _static_files()
        title = html.escape(model.title)
        self.files["index.html"] = self.files["index.html"].replace(b"{{title}}", title.encode())
        # One extraction at a time (each already runs on both cores); checks and
        # exports in a second worker so a slow check never holds the slider back.
        self.extract_pool = ThreadPoolExecutor(1, thread_name_prefix="mcube-view-extract")
        self.other_pool = ThreadPoolExecutor(1, thread_name_prefix="mcube-view-check")

    def shutdown(self) -> None:
        self.extract_pool.shutdown(wait=False, cancel_futures=True)
        self.other_pool.shutdown(wait=False, cancel_futures=True)


def make_app(state: ViewApp):
    """The tornado Application: the page, its static files and the API."""
    import tornado.web

    class Base(tornado.web.RequestHandler):
        def set_default_headers(self):
            self.set_header("Content-Security-Policy", CSP)
            self.set_header("X-Content-Type-Options", "nosniff")
            self.set_header("Referrer-Policy", "no-referrer")
            self.set_header("X-Frame-Options", "DENY")
            self.set_header("Cross-Origin-Resource-Policy", "same-origin")
            self.set_header("Cache-Control", "no-store")
            self.clear_header("Server")

        def prepare(self):
            # Host and Origin before the token: a rebinding page learns nothing.
            if self.request.headers.get("Host", "") not in state.hosts:
                raise tornado.web.HTTPError(403, reason="Host not allowed")
            origin = self.request.headers.get("Origin")
            if origin is not None and origin not in state.origins:
                raise tornado.web.HTTPError(403, reason="Origin not allowed")
            if not (self._good(self.request.headers.get("X-Mcube-Token"))
                    or self._good(self.get_cookie(state.cookie))
                    or (self.request.path == "/" and self._good(self.get_query_argument("token", None)))):
                raise tornado.web.HTTPError(403, reason="Token required")

        @staticmethod
        def _good(value) -> bool:
            return bool(value) and hmac.compare_digest(str(value).encode(), state.token.encode())

        def log_exception(self, typ, value, tb):
            if isinstance(value, tornado.web.HTTPError):
                return  # a refusal, answered with its status; nothing to log
            from .errors import bug_summary

            # One line, as every mcube error; the traceback with --debug.
            log.error("view: internal error in %s: %s (a bug; rerun with --debug for the traceback)",
                      self.request.path, bug_summary(value), exc_info=(typ, value, tb) if log.isEnabledFor(
                          logging.DEBUG) else None)

        def write_error(self, status_code, **kwargs):
            self.set_header("Content-Type", "text/plain; charset=utf-8")
            self.finish(f"{status_code} {self._reason}\n")

        def send_json(self, obj):
            self.set_header("Content-Type", "application/json; charset=utf-8")
            self.finish(json.dumps(obj))

        def send_binary(self, data: bytes):
            self.set_header("Content-Type", "application/octet-stream")
            self.finish(data)

        def number(self, name: str) -> float:
            try:
                value = float(self.get_query_argument(name))
            except (tornado.web.MissingArgumentError, ValueError):
                raise tornado.web.HTTPError(400, reason=f"{name} must be a number") from None
            if value != value or value in (float("inf"), float("-inf")):
                raise tornado.web.HTTPError(400, reason=f"{name} must be finite")
            return value

        async def run(self, pool, fn, *args, **kwargs):
            loop = asyncio.get_running_loop()
            try:
                return await loop.run_in_executor(pool, lambda: fn(*args, **kwargs))
            except McubeError as exc:
                raise tornado.web.HTTPError(400, reason=" ".join(str(exc).splitlines())[:300]) from None

    class Page(Base):
        def get(self):
            if self.get_query_argument("token", None) is not None:
                self.set_cookie(state.cookie, state.token, httponly=True, samesite="Strict", path="/")
                self.redirect("/", status=303)
                return
            self.set_header("Content-Type", "text/html; charset=utf-8")
            self.finish(state.files["index.html"])

    class Static(Base):
        def get(self, name):
            if name not in STATIC:  # a table lookup: no path from the request reaches the file system
                raise tornado.web.HTTPError(404, reason="Not found")
            self.set_header("Content-Type", STATIC[name])
            self.finish(state.files[name])

    from .render import view

    class Info(Base):
        async def get(self):
            self.send_json(await self.run(state.other_pool, view.info_payload, state.model))

    class Surface(Base):
        async def get(self):
            iso, detail = self.number("iso"), self.get_query_argument("detail", "full")
            t0 = time.perf_counter()
            mesh, head = await self.run(state.extract_pool, view.surface, state.model, iso, detail)
            data = view.pack_meshes([mesh], state.model.centre, {**head, "server_ms": round(
                (time.perf_counter() - t0) * 1000, 1)})
            self.send_binary(data)

    class Figures(Base):
        async def get(self):
            iso, detail = self.number("iso"), self.get_query_argument("detail", "full")
            self.send_json(await self.run(state.other_pool, view.surface_figures, state.model, iso, detail))

    class Labels(Base):
        async def get(self):
            self.send_binary(await self.run(state.extract_pool, view.labels_payload, state.model))

    class LabelFigures(Base):
        async def get(self):
            self.send_json(await self.run(state.other_pool, view.labels_figures, state.model))

    class Slice(Base):
        async def get(self):
            plane = self.get_query_argument("plane", "axial")
            pos = self.number("position") if self.get_query_argument("position", None) is not None else None
            self.send_binary(await self.run(state.other_pool, view.slice_payload, state.model, plane, pos))

    class Export(Base):
        async def post(self):
            if not self.request.headers.get("Content-Type", "").startswith("application/json"):
                raise tornado.web.HTTPError(415, reason="JSON expected")
            try:
                body = json.loads(self.request.body or b"{}")
                assert isinstance(body, dict)
            except (ValueError, AssertionError):
                raise tornado.web.HTTPError(400, reason="bad JSON") from None
            kwargs = {"fmt": str(body.get("format", "stl"))}
            if state.model.is_labels:
                labels = body.get("labels")
                if not isinstance(labels, list) or not all(isinstance(v, int) for v in labels):
                    raise tornado.web.HTTPError(400, reason="labels must be a list of label numbers")
                kwargs["labels"] = labels
            else:
                iso = body.get("iso")
                if not isinstance(iso, (int, float)) or isinstance(iso, bool):
                    raise tornado.web.HTTPError(400, reason="iso must be a number")
                preset = body.get("preset")
                if preset is not None and preset not in view.VIEW_PRESETS:
                    raise tornado.web.HTTPError(400, reason="unknown preset")
                kwargs.update(iso=float(iso), preset=preset)
            res = await self.run(state.other_pool, view.export, state.model, state.export_dir, **kwargs)
            log.info("view: exported %s", ", ".join(res["files"]))
            self.send_json(res)

    def log_request(handler):
        # No query strings: the first load carries the token.
        r = handler.request
        log.debug("view: %d %s %s %.0f ms", handler.get_status(), r.method, r.path, 1000 * r.request_time())

    return tornado.web.Application([
        (r"/", Page),
        (r"/static/([A-Za-z0-9._-]+)", Static),
        (r"/api/info", Info),
        (r"/api/surface", Surface),
        (r"/api/figures", Figures),
        (r"/api/labels", Labels),
        (r"/api/label-figures", LabelFigures),
        (r"/api/slice", Slice),
        (r"/api/export", Export),
    ], log_function=log_request, compress_response=False, xsrf_cookies=False,
        default_handler_class=_not_found(Base))


def _not_found(base):
    import tornado.web

    class NotFound(base):
        def prepare(self):
            super().prepare()
            raise tornado.web.HTTPError(404, reason="Not found")

    return NotFound


def _bind(host: str, port: int) -> list[socket.socket]:
    from tornado.netutil import bind_sockets

    try:
        return bind_sockets(port, address=host, family=socket.AF_UNSPEC if host != "127.0.0.1" else socket.AF_INET)
    except OSError as exc:
        raise UsageError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); pick another --port") from None


def serve(model, *, host: str = "127.0.0.1", port: int = 0, export_dir: str | Path = ".",
          open_browser: bool = True, ready=None) -> int:
    """Serve ``model`` until SIGINT/SIGTERM (or ``ready``'s stop event); returns the exit code (0).

    Prints the page's URL with its token as the first line on stdout.
    ``ready``: for tests, a callable given ``(url, stop)`` once listening, where
    ``stop()`` ends the server from any thread.
    """
    export_dir = Path(export_dir)
    if not export_dir.is_dir():
        raise OutputError(f"--export-dir {export_dir} is not a folder; create it first")
    if host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("view: listening on %s: anyone who can reach it and has the token can read this scan's "
                    "surfaces and write exports; use the default 127.0.0.1 unless you need otherwise", host)
    sockets = _bind(host, port)
    port = sockets[0].getsockname()[1]
    token = secrets.token_urlsafe(24)
    state = ViewApp(model, token=token, export_dir=export_dir, host=host, port=port)
    shown = "127.0.0.1" if host in ("127.0.0.1", "localhost", *WILDCARD) else _bracket(host)
    url = f"http://{shown}:{port}/?token={token}"
    return asyncio.run(_main(state, sockets, url, open_browser, ready))


async def _main(state: ViewApp, sockets, url: str, open_browser: bool, ready) -> int:
    from tornado.httpserver import HTTPServer

    logging.getLogger("tornado.access").setLevel(logging.CRITICAL)
    server = HTTPServer(make_app(state), xheaders=False, max_body_size=1 << 16)
    server.add_sockets(sockets)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (ValueError, NotImplementedError, RuntimeError):  # not the main thread (tests), or Windows
            pass
    sys.stdout.write(url + "\n")
    sys.stdout.flush()
    log.info("view: serving %s; Ctrl-C to stop", state.model.title)
    if open_browser:
        threading.Thread(target=_open, args=(url,), daemon=True).start()
    if ready is not None:
        ready(url, lambda: loop.call_soon_threadsafe(stop.set))
    try:
        await stop.wait()
    finally:
        server.stop()
        await server.close_all_connections()
        state.shutdown()
    log.info("view: stopped")
    return 0


def _open(url: str) -> None:
    import webbrowser

    try:
        if not webbrowser.open(url):
            log.info("view: no browser found; open the URL above")
    except Exception:  # a broken browser setup must not end the server
        log.info("view: the browser could not be started; open the URL above")
