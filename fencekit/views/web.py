"""`telemetry.web`: the live page, the MJPEG stream, events (SSE), /status and /metrics.

Read-only by construction: GET is the only method served (anything else is 405) and no
route reaches the robot or the config. Every browser gets its own small queue; a slow or
stalled one loses its oldest frames and events, and only its own thread waits on its
socket, so no browser can hold up the view thread, let alone the control loop. Bound to
loopback, requests must also name a loopback Host (no DNS rebinding); with a token, every
request must carry it.
"""

from __future__ import annotations

import hmac
import json
import logging
import socket
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from fencekit.config import WebConfig
from fencekit.errors import FencekitError
from fencekit.views.hub import lower_priority
from fencekit.views.page import CSP, HTML

if TYPE_CHECKING:
    from fencekit.views.hub import Views

log = logging.getLogger("fencekit.views")

EVENT_QUEUE = 64
"""Events a browser may fall behind by before it loses the oldest."""
CLIENT_TIMEOUT_S = 10.0
"""A browser that takes no data for this long is disconnected."""
KEEPALIVE_S = 10.0
BOUNDARY = b"fencekitframe"
MJPEG_TYPE = f"multipart/x-mixed-replace; boundary={BOUNDARY.decode()}"
HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
}


class ClientQueue:
    """One browser's queue: bounded, the oldest item dropped (and counted) when full."""

    def __init__(self, size: int):
        self.items: deque[bytes] = deque(maxlen=size)
        self.dropped = 0
        self.closed = False
        self._cond = threading.Condition()

    def put(self, item: bytes) -> None:
        with self._cond:
            if len(self.items) == self.items.maxlen:
                self.dropped += 1
            self.items.append(item)
            self._cond.notify()

    def get(self, timeout: float) -> bytes | None:
        """The oldest item, or None after `timeout` or once closed."""
        with self._cond:
            if not self.items and not self.closed:
                self._cond.wait(timeout)
            return self.items.popleft() if self.items else None

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


class Fanout:
    """The same item to every subscriber's queue, never waiting for any of them."""

    def __init__(self, size: int):
        self.size = size
        self.queues: set[ClientQueue] = set()
        self.dropped_by_gone = 0
        self._lock = threading.Lock()

    def subscribe(self) -> ClientQueue:
        queue = ClientQueue(self.size)
        with self._lock:
            self.queues.add(queue)
        return queue

    def unsubscribe(self, queue: ClientQueue) -> None:
        with self._lock:
            if queue in self.queues:
                self.queues.discard(queue)
                self.dropped_by_gone += queue.dropped

    def send(self, item: bytes) -> None:
        with self._lock:
            queues = list(self.queues)
        for queue in queues:
            queue.put(item)

    def dropped(self) -> int:
        with self._lock:
            return self.dropped_by_gone + sum(q.dropped for q in self.queues)

    def close(self) -> None:
        with self._lock:
            queues = list(self.queues)
        for queue in queues:
            queue.close()


class WebServer:
    """A ThreadingHTTPServer on its own thread, fed by the view thread."""

    def __init__(self, settings: WebConfig, views: Views):
        self.settings = settings
        self.views = views
        self.frames = Fanout(1)
        self.events = Fanout(EVENT_QUEUE)
        self.jpeg: bytes | None = None
        self.token = settings.token.get_secret_value().encode() if settings.token else None
        self.check_host = WebConfig.is_loopback(settings.host)
        self._slots = threading.BoundedSemaphore(settings.max_clients)
        self._last_frame = 0.0
        try:
            self.httpd = _Server(settings.host, settings.port, self)
        except OSError as exc:
            raise FencekitError(
                f"telemetry.web: cannot listen on {settings.host}:{settings.port}: "
                f"{exc.strerror or exc}"
            ) from None
        self.port = int(self.httpd.server_address[1])
        self._thread = threading.Thread(target=self._serve, name="fencekit-web", daemon=True)
        self._thread.start()
        log.info("live view on %s", self.url)

    def _serve(self) -> None:
        lower_priority()  # and so every request thread started from here
        self.httpd.serve_forever(poll_interval=0.2)

    @property
    def url(self) -> str:
        host = self.settings.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/"

    # --- fed by the view thread ------------------------------------------------------
    def send_frame(self, image: np.ndarray) -> None:
        """Encode once, at most at `web.fps`, and hand the same bytes to every stream."""
        now = time.monotonic()
        if now - self._last_frame < 1.0 / self.settings.fps:
            return
        import cv2

        quality = [cv2.IMWRITE_JPEG_QUALITY, self.settings.jpeg_quality]
        ok, buf = cv2.imencode(".jpg", image, quality)
        if not ok:
            raise ValueError("JPEG encoding failed")
        self._last_frame = now
        self.jpeg = buf.tobytes()
        self.frames.send(self.jpeg)

    def send_event(self, kind: str, data: dict[str, Any]) -> None:
        self.events.send(sse(kind, data))

    def clients(self) -> int:
        return len(self.frames.queues) + len(self.events.queues)

    def dropped(self) -> int:
        return self.frames.dropped() + self.events.dropped()

    def close(self) -> None:
        self.frames.close()
        self.events.close()
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(2.0)

    # --- used by the request threads -------------------------------------------------
    def admit_stream(self) -> bool:
        return self._slots.acquire(blocking=False)

    def leave_stream(self) -> None:
        self._slots.release()


def sse(kind: str, data: dict[str, Any]) -> bytes:
    return f"event: {kind}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


class BoundedServer(ThreadingHTTPServer):
    """One thread per connection, but never more than `limit` at once: sockets that open
    and say nothing would otherwise each hold a thread until their timeout. One beyond the
    bound is closed unanswered. Shared by the web view and the metrics port."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, host: str, port: int, handler: type[BaseHTTPRequestHandler], limit: int):
        self.address_family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.connections = threading.BoundedSemaphore(limit)
        super().__init__((host.strip("[]"), port), handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self.connections.acquire(blocking=False):
            self.shutdown_request(request)  # too many at once: closed unanswered
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.connections.release()


class _Server(BoundedServer):
    def __init__(self, host: str, port: int, web: WebServer):
        self.web = web
        super().__init__(host, port, _Handler, connection_limit(web.settings))


def connection_limit(settings: WebConfig) -> int:
    """Connections at once: every stream allowed, and as many again for plain requests."""
    return 2 * settings.max_clients + 8


class ReadOnlyHandler(BaseHTTPRequestHandler):
    """What fencekit's HTTP servers (the web view, the metrics port) share: GET only, every
    request first through `refusal` (Host header, token), the same headers on every reply.
    A subclass gives `do_GET`, `access()` and `log_name`."""

    server_version = "fencekit"
    sys_version = ""
    log_name = "http"

    def access(self) -> tuple[bytes | None, bool]:
        """(the token a request must carry or None, whether the Host header is checked)."""
        raise NotImplementedError

    def _refuse(self) -> None:
        """Read-only: nothing but GET, whatever the route."""
        if self._admitted(urlsplit(self.path).query):
            self._reply(405, b"read-only: only GET is served\n", "text/plain", {"Allow": "GET"})

    do_POST = do_PUT = do_DELETE = do_PATCH = do_HEAD = do_OPTIONS = do_CONNECT = _refuse

    def _admitted(self, query: str) -> bool:
        refused = refusal(self.headers, query, *self.access())
        if refused is not None:
            self._reply(*refused)
        return refused is None

    def _reply(
        self, code: int, body: bytes, content_type: str, extra: dict[str, str] | None = None
    ) -> None:
        self.send_response(code)
        self._headers(content_type, {"Content-Length": str(len(body)), **(extra or {})})
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _headers(self, content_type: str, extra: dict[str, str]) -> None:
        self.send_header("Content-Type", content_type)
        for name, value in {**HEADERS, **extra}.items():
            self.send_header(name, value)

    def log_message(self, format: str, *args: Any) -> None:
        log.debug(f"{self.log_name} %s: " + format, self.address_string(), *args)


class _Handler(ReadOnlyHandler):
    server: _Server
    timeout = CLIENT_TIMEOUT_S
    log_name = "web"

    def access(self) -> tuple[bytes | None, bool]:
        return self.server.web.token, self.server.web.check_host

    def do_GET(self) -> None:
        url = urlsplit(self.path)
        if not self._admitted(url.query):
            return
        web = self.server.web
        if url.path == "/":
            self._reply(200, HTML, "text/html; charset=utf-8", {"Content-Security-Policy": CSP})
        elif url.path == "/status":
            body = json.dumps(web.views.status(), separators=(",", ":")).encode()
            self._reply(200, body, "application/json")
        elif url.path == "/metrics":
            from prometheus_client import CONTENT_TYPE_LATEST

            metrics = web.views.metrics
            self._reply(200, metrics.text() if metrics else b"", CONTENT_TYPE_LATEST)
        elif url.path == "/snapshot.jpg":
            jpeg = web.jpeg
            if jpeg is None:
                self._reply(503, b"no frame yet\n", "text/plain")
            else:
                self._reply(200, jpeg, "image/jpeg")
        elif url.path == "/stream.mjpg":
            self._stream(web.frames, self._mjpeg_part, MJPEG_TYPE)
        elif url.path == "/events":
            self._stream(web.events, lambda item: item, "text/event-stream")
        else:
            self._reply(404, b"not found\n", "text/plain")

    def _stream(self, fanout: Fanout, part: Any, content_type: str) -> None:
        web = self.server.web
        if not web.admit_stream():
            self._reply(503, b"too many viewers\n", "text/plain", {"Retry-After": "5"})
            return
        queue = fanout.subscribe()
        sent: set[bytes] = set()
        """What was sent before the queue's turn came (the queue may hold it too)."""
        try:
            self.send_response(200)
            self._headers(content_type, {"Connection": "close"})
            self.end_headers()
            if fanout is web.frames:
                if web.jpeg is not None:
                    queue.put(web.jpeg)
            else:
                self.wfile.write(b"retry: 2000\n\n")
                history = [sse("change", event) for event in web.views.history()]
                sent = set(history)
                self.wfile.write(b"".join(history))
                self.wfile.write(sse("status", web.views.status()))
            self._pump(queue, part, fanout is web.events, sent)
        except OSError:  # the browser went away, or stalled past CLIENT_TIMEOUT_S
            pass
        finally:
            fanout.unsubscribe(queue)
            web.leave_stream()
            self.close_connection = True

    def _pump(self, queue: ClientQueue, part: Any, keepalive: bool, sent: set[bytes]) -> None:
        quiet_since = time.monotonic()
        while not queue.closed:
            item = queue.get(timeout=1.0)
            if item in sent:
                sent.discard(item)
            elif item is not None:
                self.wfile.write(part(item))
                quiet_since = time.monotonic()
            elif keepalive and time.monotonic() - quiet_since > KEEPALIVE_S:
                self.wfile.write(b": keep-alive\n\n")
                quiet_since = time.monotonic()

    @staticmethod
    def _mjpeg_part(jpeg: bytes) -> bytes:
        head = b"--%s\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n"
        return head % (BOUNDARY, len(jpeg)) + jpeg + b"\r\n"


def refusal(
    headers: Any, query: str, token: bytes | None, check_host: bool
) -> tuple[int, bytes, str, dict[str, str]] | None:
    """Why a request is refused (status, body, type, headers), or None to serve it: on a
    loopback address the Host header must name one (no DNS rebinding); with a token, the
    request must carry it (Authorization: Bearer, or ?token=). Shared by the web view and
    the metrics port."""
    if check_host and not _loopback_host(headers.get("Host", "")):
        return 403, b"the Host header must name a loopback address\n", "text/plain", {}
    if token is None:
        return None
    header = headers.get("Authorization", "")
    given = header[7:].strip() if header[:7].lower() == "bearer " else ""
    given = given or (parse_qs(query).get("token") or [""])[0]
    if hmac.compare_digest(given.encode(), token):
        return None
    return (
        401,
        b"a bearer token is required\n",
        "text/plain",
        {"WWW-Authenticate": 'Bearer realm="fencekit"'},
    )


def _loopback_host(host: str) -> bool:
    name = urlsplit("//" + host).hostname or ""
    return WebConfig.is_loopback(name)
