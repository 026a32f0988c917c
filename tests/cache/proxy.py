"""A delaying, counting HTTP proxy on loopback in front of another loopback server (moto's S3 API), for tests and
benchmarks of reads from a bucket: it shows what prefetching hides instead of assuming it.

Every request waits ``latency_ms`` before it is forwarded (a round trip to a distant store), and response bodies
leave through one shared link paced to ``mbps`` megabytes a second (transfers queue behind each other, as on a
real link). It counts requests and the body bytes of every GET by object key, and serves them as JSON at
``/__proxy__/stats`` (``/__proxy__/reset`` zeroes them). Its own process (``python -m tests.cache.proxy``), so it
never competes with the reader under test for the GIL; connections to it and from it are kept alive.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import socket
import threading
import time
import urllib.parse
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from tests.cache.s3 import loopback_process

CHUNK = 64 * 1024
HOP = {"connection", "keep-alive", "transfer-encoding", "proxy-connection", "upgrade", "te", "trailer"}


class Link:
    """One shared link of ``bytes_per_s`` (None: unlimited): each chunk is sent once the chunks before it have."""

    def __init__(self, bytes_per_s: float | None) -> None:
        self.rate, self._next, self._lock = bytes_per_s, 0.0, threading.Lock()

    def pace(self, n: int) -> None:
        if not self.rate:
            return
        with self._lock:
            now = time.monotonic()
            self._next = max(self._next, now) + n / self.rate
            until = self._next
        time.sleep(max(0.0, until - time.monotonic()))


class Stats:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        with self._lock:
            self.requests, self.gets = 0, {}

    def add(self, method: str, key: str, nbytes: int) -> None:
        with self._lock:
            self.requests += 1
            if method == "GET":
                count, total = self.gets.get(key, (0, 0))
                self.gets[key] = (count + 1, total + nbytes)

    def doc(self) -> dict:
        with self._lock:
            return {"requests": self.requests, "gets": {k: list(v) for k, v in self.gets.items()}}


def make_handler(upstream: str, latency_s: float, link: Link, stats: Stats):
    target = urllib.parse.urlsplit(upstream)
    local = threading.local()

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        # TCP_NODELAY: without it a response's headers and body leave as two writes, and Nagle's algorithm holds the
        # second until the client's delayed ACK (~40 ms on loopback): every request paid that on top of the delay
        disable_nagle_algorithm = True

        def log_message(self, *args) -> None:  # quiet
            pass

        def _body(self) -> bytes:
            if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
                parts = []
                while True:
                    size = int(self.rfile.readline().split(b";")[0].strip() or b"0", 16)
                    if size == 0:
                        while self.rfile.readline().strip():
                            pass
                        return b"".join(parts)
                    parts.append(self.rfile.read(size))
                    self.rfile.readline()
            n = int(self.headers.get("Content-Length") or 0)
            return self.rfile.read(n) if n else b""

        def _own(self, doc: dict) -> None:
            raw = json.dumps(doc).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(raw)))
            self.end_headers()
            self.wfile.write(raw)

        def _forward(self) -> None:
            if self.path.startswith("/__proxy__/"):
                doc = stats.doc()
                if self.path.endswith("/reset"):
                    stats.reset()
                self._own(doc)  # the counts until now
                return
            body = self._body()
            if latency_s:
                time.sleep(latency_s)
            headers = {k: v for k, v in self.headers.items() if k.lower() not in HOP}
            for attempt in (0, 1):  # a kept-alive upstream connection the server closed: once more, fresh
                conn = getattr(local, "conn", None)
                if conn is None:
                    conn = local.conn = http.client.HTTPConnection(target.hostname, target.port, timeout=300)
                    conn.connect()
                    conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # as above, towards moto
                try:
                    conn.request(self.command, self.path, body=body or None, headers=headers)
                    resp = conn.getresponse()
                    data = resp.read()
                    break
                except (http.client.HTTPException, ConnectionError):
                    conn.close()
                    local.conn = None
                    if attempt:
                        raise
            self.send_response(resp.status, resp.reason)
            for k, v in resp.getheaders():
                if k.lower() not in HOP and not (k.lower() == "content-length" and self.command != "HEAD"):
                    self.send_header(k, v)
            if self.command != "HEAD":
                self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            if self.command != "HEAD":
                for at in range(0, len(data), CHUNK):
                    piece = data[at : at + CHUNK]
                    link.pace(len(piece))
                    self.wfile.write(piece)
            stats.add(self.command, urllib.parse.urlsplit(self.path).path.lstrip("/"), len(data))

        do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = _forward

    return Handler


def fetch_stats(url: str, reset: bool = False) -> dict:
    """The proxy's counts so far (``reset``: then zeroed)."""
    import urllib.request

    with urllib.request.urlopen(f"{url}/__proxy__/{'reset' if reset else 'stats'}", timeout=30) as r:
        return json.load(r)


@contextlib.contextmanager
def delaying_proxy(upstream: str, latency_ms: float = 0.0, mbps: float | None = None) -> Iterator[str]:
    """A running proxy to ``upstream`` (its own process on 127.0.0.1); yields its URL."""
    args = ["--upstream", upstream, "--latency-ms", str(latency_ms)] + (["--mbps", str(mbps)] if mbps else [])
    with loopback_process(lambda port: ["-m", "tests.cache.proxy", "--port", str(port), *args], "the proxy") as url:
        yield url


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--latency-ms", type=float, default=0.0)
    ap.add_argument("--mbps", type=float, default=None, help="the link's megabytes per second (default: no cap)")
    a = ap.parse_args()
    link = Link(a.mbps * 1e6 if a.mbps else None)
    server = ThreadingHTTPServer(("127.0.0.1", a.port), make_handler(a.upstream, a.latency_ms / 1e3, link, Stats()))
    server.daemon_threads = True
    server.serve_forever()


if __name__ == "__main__":
    main()
