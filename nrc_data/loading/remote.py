"""Objects in remote storage (``s3://``, ``gs://``, ``http(s)://``), fetched whole with retries.

s3:// and gs:// go through fsspec (s3fs and gcsfs: ``pip install 'nrc[remote]'``);
http(s):// through the standard library's http.client (fsspec's http, through aiohttp,
downloaded at about 60% of a plain download's speed here, and needs no more than a GET with a
Range). Either way an object is read in chunks from an offset, so that a connection dropped
mid-object resumes where it stopped.

A fetch that fails for a reason that may pass (a dropped or refused connection, a timeout, a
5xx answer) is tried again after a wait that doubles (``RETRY``), as long as tries bring
bytes; after ``RETRY.tries`` tries in a row that brought none, one line naming the URL and the
last error. What no retry mends (no such object, access denied, s3 without credentials) is one
line at once.
"""

from __future__ import annotations

import hashlib
import http.client
import io
import time
import urllib.parse
from dataclasses import dataclass
from typing import BinaryIO

from nrc_data.run.errors import DatasetError

SCHEMES = ("s3", "gs", "gcs", "http", "https")  # what goes through here and the cache (pipe: and others: webdataset)
CONNECT_TIMEOUT_S = 10.0  # a server that is down or unreachable: one line after the tries, no hang
READ_TIMEOUT_S = 60.0  # a connection that stalls mid-object counts as dropped
CHUNK = 1 << 20  # bytes read at a time (s3 and gs: a ranged GET each, from fsspec's blocks of BLOCK)
BLOCK = 16 << 20  # s3 and gs: bytes a ranged GET fetches


@dataclass(frozen=True)
class Retry:
    """How often a fetch is tried: ``tries`` in a row that bring no byte, waiting ``first_wait_s``
    after the first, then twice as long after each (the defaults: 0.5, 1, 2, 4 s)."""

    tries: int = 5
    first_wait_s: float = 0.5


RETRY = Retry()


@dataclass(frozen=True)
class RemoteShard:
    """A shard in remote storage and what its pair dataset's manifest lists of it (None where
    no manifest lists it): its sha256 and size, and the manifest's own sha256 (``dataset``)."""

    url: str
    sha256: str | None = None
    bytes: int | None = None
    dataset: str | None = None


class Cancelled(Exception):
    """A wait for a shard (another reader's fetch of it) stopped because its reader closed."""


class LocalWriteError(OSError):
    """A fetched object that could not be written where it goes (a full disk), naming the file."""


def is_remote(url: str) -> bool:
    return "://" in url and url.split("://", 1)[0].lower() in SCHEMES


def read_remote(url: str, missing_ok: bool = False) -> bytes | None:
    """The object at ``url`` whole (a manifest); None for one that does not exist when
    ``missing_ok``."""
    out = io.BytesIO()
    try:
        download(url, out)
    except FileNotFoundError:
        if missing_ok:
            return None
        raise DatasetError(f"{url}: not found") from None
    return out.getvalue()


def remote_size(url: str) -> int:
    """The bytes of the object at ``url`` (for a shard no manifest lists)."""
    def attempt() -> int:
        stream, size = _open(url, 0)
        stream.close()
        return size

    return _tried(url, attempt, progressed=lambda: False)


def download(url: str, out: BinaryIO, size: int | None = None, sha256: str | None = None) -> None:
    """Write the object at ``url`` into ``out`` (empty, at offset 0), resuming after a dropped
    connection; then check it against ``size`` and ``sha256`` (a manifest's; None: unchecked).
    DatasetError in one line naming ``url``: after the tries (see ``Retry``), for a size or
    sha256 not the manifest's, for what no retry mends; FileNotFoundError for no such object.
    A fetch once begun goes on to its end (the cache's readers wait for it, see cache.py)."""
    state = {"done": 0, "hash": hashlib.sha256()}
    buffer = memoryview(bytearray(CHUNK))  # one, reused (not a fresh bytes object a read)

    def attempt() -> None:
        stream, total = _open(url, state["done"])
        try:
            if size is not None and total != size:
                raise DatasetError(f"{url}: {total} bytes, but its manifest lists {size}: the shard changed on "
                                   "the server since its manifest was written")
            while state["done"] < total:
                n = stream.readinto(buffer[:min(CHUNK, total - state["done"])])
                if not n:
                    raise ConnectionError(f"connection closed after {state['done']} of {total} bytes")
                try:
                    out.write(buffer[:n])
                except OSError as e:  # the local disk's (full, say): no retry mends it
                    raise LocalWriteError(e.errno, e.strerror, getattr(out, "name", None)) from e
                state["hash"].update(buffer[:n])
                state["done"] += n
        finally:
            stream.close()

    _tried(url, attempt, progressed=_progress(state))
    if sha256 is not None and state["hash"].hexdigest() != sha256:
        raise DatasetError(f"{url}: its sha256 differs from its manifest's: the shard changed on the server since "
                           "its manifest was written (the download was discarded)")


def _progress(state: dict):
    """Whether the last try brought bytes (then the tries start again)."""
    seen = [state["done"]]

    def progressed() -> bool:
        moved = state["done"] > seen[0]
        seen[0] = state["done"]
        return moved

    return progressed


def _tried(url: str, attempt, progressed):
    """``attempt()`` until it succeeds, tried again after an error that may pass (see
    ``Retry``); DatasetError in one line naming ``url`` after the last try."""
    failures, wait = 0, RETRY.first_wait_s
    while True:
        try:
            return attempt()
        except (FileNotFoundError, DatasetError, LocalWriteError):
            raise
        except Exception as e:  # noqa: BLE001: sorted below; what may not pass is raised as one line
            if not _may_pass(e):
                raise DatasetError(f"{url}: cannot fetch ({_said(url, e)})") from e
            if progressed():
                failures, wait = 0, RETRY.first_wait_s
            failures += 1
            if failures >= RETRY.tries:
                raise DatasetError(f"{url}: cannot fetch after {RETRY.tries} tries ({_said(url, e)})") from e
            time.sleep(wait)
            wait *= 2


# Errors that may pass, by class name: the optional libraries' (botocore, aiohttp, gcsfs) are
# not imported to test them.
_PASSING = {"EndpointConnectionError", "ConnectionClosedError", "ReadTimeoutError", "ConnectTimeoutError",
            "HTTPClientError", "ResponseStreamingError", "IncompleteReadError", "ClientPayloadError",
            "ServerDisconnectedError", "ClientConnectionError", "ServerTimeoutError", "HttpError",
            "TransferEncodingError"}


def _may_pass(error: Exception) -> bool:
    if isinstance(error, (PermissionError, IsADirectoryError, NotADirectoryError)):
        return False
    if isinstance(error, ServerAnswer):
        return error.status >= 500 or error.status == 429
    if isinstance(error, (OSError, http.client.HTTPException)):
        return True
    return any(cls.__name__ in _PASSING for cls in type(error).__mro__)


def _said(url: str, error: Exception) -> str:
    """An error as the line naming ``url`` says it: s3 without credentials names where they go."""
    if type(error).__name__ == "NoCredentialsError":
        return ("no AWS credentials: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or AWS_PROFILE) in the "
                "environment, or write them to ~/.aws/credentials")
    text = str(error).strip() or type(error).__name__
    return text.splitlines()[0]


class ServerAnswer(OSError):
    """An HTTP answer other than the object: its status."""

    def __init__(self, status: int, reason: str):
        super().__init__(f"HTTP {status} {reason}".strip())
        self.status = status


def _open(url: str, start: int) -> tuple[BinaryIO, int]:
    """A stream of the object at ``url`` from byte ``start``, and the object's size."""
    scheme = url.split("://", 1)[0].lower()
    return _open_http(url, start) if scheme in ("http", "https") else _open_fsspec(url, start)


def _open_http(url: str, start: int, redirects: int = 5) -> tuple[BinaryIO, int]:
    """A GET of ``url`` from byte ``start``, following up to ``redirects`` redirections (a
    store's public URL often answers with one)."""
    parts = urllib.parse.urlsplit(url)
    kind = http.client.HTTPSConnection if parts.scheme.lower() == "https" else http.client.HTTPConnection
    conn = kind(parts.netloc, timeout=CONNECT_TIMEOUT_S)
    try:
        conn.connect()
        conn.sock.settimeout(READ_TIMEOUT_S)
        target = parts.path + (f"?{parts.query}" if parts.query else "")
        conn.request("GET", target, headers={"Range": f"bytes={start}-"} if start else {})
        answer = conn.getresponse()
        if answer.status in (301, 302, 303, 307, 308) and answer.getheader("Location") and redirects:
            conn.close()
            return _open_http(urllib.parse.urljoin(url, answer.getheader("Location")), start, redirects - 1)
        if answer.status == 404:
            raise FileNotFoundError(url)
        if answer.status in (401, 403):
            raise PermissionError(f"HTTP {answer.status} {answer.reason}")
        if answer.status == 200 and start:  # the server ignored the range
            raise ServerAnswer(answer.status, "without the range asked for (no Range support)")
        if answer.status not in (200, 206):
            raise ServerAnswer(answer.status, answer.reason)
        length = answer.getheader("Content-Length")
        if length is None:
            raise ServerAnswer(answer.status, "without a Content-Length")
        return _Closing(answer, conn), start + int(length)
    except BaseException:
        conn.close()
        raise


class _Closing:
    """An HTTP answer's body that closes its connection with it."""

    def __init__(self, answer, conn):
        self.answer, self.conn = answer, conn

    def readinto(self, buffer) -> int:
        return self.answer.readinto(buffer)

    def close(self) -> None:
        self.conn.close()


FILESYSTEMS = {"s3": "s3fs", "gs": "gcsfs", "gcs": "gcsfs"}  # the package fsspec reads each scheme with


def _open_fsspec(url: str, start: int) -> tuple[BinaryIO, int]:
    scheme = url.split("://", 1)[0].lower()
    try:
        import fsspec

        fs, path = fsspec.core.url_to_fs(url, **_options(scheme))
    except ImportError:  # fsspec's says "Install s3fs to access S3", naming no extra
        raise DatasetError(f"{url}: reading it needs {FILESYSTEMS[scheme]} (pip install 'nrc[remote]')") from None
    if hasattr(fs, "retries"):
        fs.retries = 1  # s3fs's own tries (5, on errors that may pass) would multiply ours
    stream = fs.open(path, "rb", block_size=BLOCK, cache_type="readahead")
    stream.seek(start)
    return stream, stream.size


def _options(scheme: str) -> dict:
    """The filesystem's timeouts, its own retries off (ours are here)."""
    if scheme == "s3":
        return {"config_kwargs": {"connect_timeout": CONNECT_TIMEOUT_S, "read_timeout": READ_TIMEOUT_S,
                                  "retries": {"max_attempts": 1, "mode": "standard"}}}
    return {"timeout": READ_TIMEOUT_S}
