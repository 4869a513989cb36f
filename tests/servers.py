"""Servers for the tests of remote shards, on 127.0.0.1 only, each started on a free port and
stopped by its fixture: an HTTP file server with Range support and the faults a test sets, and
moto's S3 server; and their fixtures (a test module imports those it uses: a conftest.py
beside tests/conftest.py would take its name in the processes tests spawn).
``benchmarks/loader.py`` measures from the same HTTP server."""

from __future__ import annotations

import contextlib
import re
import shutil
import sys
import threading
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

RANGE = re.compile(r"bytes=(\d*)-(\d*)$")
CHUNK = 1 << 20  # bytes written at a time where a fault may cut the body


class FileServer:
    """The files under ``root`` over HTTP/1.1 (keep-alive), with HEAD and single byte ranges
    (``Range: bytes=a-b`` and ``bytes=a-``: 206 and Content-Range; what fsspec reads by, and
    which Python's http.server lacks). Faults, set per path (relative to ``root``) by a test:

    - ``drop[path] = (n, times)``: the next ``times`` GETs of it send ``n`` bytes of the body and
      close the connection (a server that drops mid-shard);
    - ``status[path] = (code, times)``: the next ``times`` requests of it are answered ``code``;
    - ``moved[path] = other``: requests of it are redirected (302) to ``other``;
    - ``stall[path] = n``: every GET of it sends ``n`` bytes of the body and then nothing until
      the server stops (a download in progress, for as long as a test needs one);
    - ``stop()``: the server is gone (connections refused).

    A shard changed on the server is a file of ``root`` written anew. ``gets`` counts the GETs
    of each path (the bodies served: what a test checks was fetched once)."""

    def __init__(self, root: Path):
        self.root = Path(root).resolve()
        self.drop: dict[str, tuple[int, int]] = {}
        self.status: dict[str, tuple[int, int]] = {}
        self.stall: dict[str, int] = {}
        self.moved: dict[str, str] = {}
        self.stopping = threading.Event()
        self.gets: Counter[str] = Counter()
        self.lock = threading.Lock()
        self.httpd = _QuietServer(("127.0.0.1", 0), _handler(self))
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def stop(self) -> None:
        self.stopping.set()
        if self.thread.is_alive():
            self.httpd.shutdown()
            self.thread.join(timeout=5)
        self.httpd.server_close()

    def take_fault(self, faults: dict, path: str):
        """The fault set for ``path``, counted down (None: none left)."""
        with self.lock:
            if path not in faults:
                return None
            value, times = faults[path]
            if times <= 1:
                del faults[path]
            else:
                faults[path] = (value, times - 1)
            return value


class _QuietServer(ThreadingHTTPServer):
    """A client that leaves mid-body (a fetch refused for its size, a reader closed) is no
    server error: not printed (its traceback would land in another test's output)."""

    def handle_error(self, request, client_address):
        if not isinstance(sys.exc_info()[1], ConnectionError):
            super().handle_error(request, client_address)


def _handler(server: FileServer) -> type:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *args):  # quiet: pytest shows what fails
            pass

        def do_HEAD(self):
            self._serve(body=False)

        def do_GET(self):
            self._serve(body=True)

        def _serve(self, body: bool) -> None:
            rel = self.path.split("?")[0].lstrip("/")
            status = server.take_fault(server.status, rel)
            if status is not None:
                return self._empty(status)
            if rel in server.moved:
                self.send_response(302)
                self.send_header("Location", f"/{server.moved[rel]}")
                self.send_header("Content-Length", "0")
                return self.end_headers()
            path = (server.root / rel).resolve()
            if not path.is_relative_to(server.root) or not path.is_file():
                return self._empty(404)
            size = path.stat().st_size
            start, stop = 0, size
            wanted = RANGE.match(self.headers.get("Range", ""))
            if wanted and wanted.group(1):
                start = int(wanted.group(1))
                stop = min(size, int(wanted.group(2)) + 1) if wanted.group(2) else size
            elif wanted and wanted.group(2):  # bytes=-n: the last n
                start = max(0, size - int(wanted.group(2)))
            if wanted and start >= size and size:
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{size}")
                self.send_header("Content-Length", "0")
                return self.end_headers()
            self.send_response(206 if wanted else 200)
            if wanted:
                self.send_header("Content-Range", f"bytes {start}-{stop - 1}/{size}")
            self.send_header("Accept-Ranges", "bytes")
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(stop - start))
            self.end_headers()
            if not body:
                return
            with server.lock:
                server.gets[rel] += 1
            drop = server.take_fault(server.drop, rel)
            stall = server.stall.get(rel)
            with open(path, "rb") as f:
                if stall is not None:
                    f.seek(start)
                    self.wfile.write(f.read(min(stall, stop - start)))
                    server.stopping.wait()
                    self.close_connection = True
                    return
                if drop is None:
                    self.connection.sendfile(f, start, stop - start)
                    return
                f.seek(start)
                self.wfile.write(f.read(min(drop, stop - start)))
                self.close_connection = True
                with contextlib.suppress(OSError):
                    self.connection.shutdown(2)

        def _empty(self, status: int) -> None:
            self.send_response(status)
            self.send_header("Content-Length", "0")
            self.end_headers()

    return Handler


class S3Server:
    """moto's S3 server on 127.0.0.1 (a free port), with ``bucket`` made; ``env`` is what a test
    sets for s3fs to reach it (fake credentials, the endpoint, no instance metadata lookups)."""

    def __init__(self, bucket: str = "nrc-test"):
        from moto.server import ThreadedMotoServer

        self.bucket = bucket
        self.moto = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        self.moto.start()
        host, port = self.moto.get_host_and_port()
        self.endpoint = f"http://{host}:{port}"
        self.env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                    "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": self.endpoint,
                    "AWS_EC2_METADATA_DISABLED": "true"}
        self.client().create_bucket(Bucket=bucket)

    def client(self):
        import boto3

        return boto3.client("s3", endpoint_url=self.endpoint, aws_access_key_id="testing",
                            aws_secret_access_key="testing", region_name="us-east-1")

    def upload_tree(self, root: Path, prefix: str) -> str:
        """Every file under ``root`` put under ``prefix``; the s3:// URL of ``prefix``."""
        client = self.client()
        for path in sorted(Path(root).rglob("*")):
            if path.is_file():
                client.put_object(Bucket=self.bucket, Key=f"{prefix}/{path.relative_to(root)}", Body=path.read_bytes())
        return f"s3://{self.bucket}/{prefix}"

    def stop(self) -> None:
        self.moto.stop()


@pytest.fixture
def served(tiny_pairs, tmp_path):
    """A FileServer of a copy of the tiny pairs (``served.root``, which a test may change):
    the pair dataset's URL is ``served.url``."""
    server = FileServer(shutil.copytree(tiny_pairs, tmp_path / "served"))
    yield server
    server.stop()


@pytest.fixture
def quick_retries(monkeypatch):
    """Tries as the default's, but waits of milliseconds (faults' tests stay fast)."""
    from nrc_data.loading import remote

    monkeypatch.setattr(remote, "RETRY", remote.Retry(tries=3, first_wait_s=0.01))


@pytest.fixture(scope="session")
def s3_server():
    server = S3Server()
    yield server
    server.stop()


@pytest.fixture
def s3_env(s3_server, monkeypatch, tmp_path):
    """The environment s3fs reaches the S3 server in (fake credentials for this test only; no
    ~/.aws files of the machine's)."""
    for name, value in {**s3_server.env, "AWS_SHARED_CREDENTIALS_FILE": str(tmp_path / "no-credentials"),
                        "AWS_CONFIG_FILE": str(tmp_path / "no-config")}.items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    return s3_server
