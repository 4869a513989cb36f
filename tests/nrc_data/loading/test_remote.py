"""Objects fetched from remote storage (loading/remote.py), against servers on 127.0.0.1: a
dropped connection resumed by range, retries with backoff, then one line naming the URL; a
server that is down; s3 without credentials."""

import io
import sys
import time

import pytest
from servers import quick_retries, s3_env, s3_server, served  # noqa: F401: fixtures

from nrc_data.loading.remote import download, read_remote, remote_size
from nrc_data.run.errors import DatasetError

SHARD = "train/pairs-000000.tar"


def fetched(url: str, **checks) -> bytes:
    out = io.BytesIO()
    download(url, out, **checks)
    return out.getvalue()


def test_a_connection_dropped_mid_shard_resumes_where_it_stopped(served):
    whole = (served.root / SHARD).read_bytes()
    served.drop[SHARD] = (len(whole) // 3, 2)  # two GETs cut a third of the way: 3 GETs in all
    assert fetched(f"{served.url}/{SHARD}", size=len(whole)) == whole
    assert served.gets[SHARD] == 3


def test_a_redirection_is_followed(served):
    served.moved["elsewhere.tar"] = SHARD
    assert fetched(f"{served.url}/elsewhere.tar") == (served.root / SHARD).read_bytes()


def test_a_server_that_keeps_dropping_is_one_line_naming_the_url_after_the_tries(served, quick_retries):
    served.drop[SHARD] = (0, 100)  # every GET closes before the first byte: no try brings any
    with pytest.raises(DatasetError) as e:
        fetched(f"{served.url}/{SHARD}")
    assert str(e.value).startswith(f"{served.url}/{SHARD}: cannot fetch after 3 tries (")
    assert "\n" not in str(e.value) and served.gets[SHARD] == 3


def test_tries_wait_twice_as_long_each_time(served, monkeypatch):
    from nrc_data.loading import remote

    waits = []
    monkeypatch.setattr(remote.time, "sleep", waits.append)
    served.status[SHARD] = (503, 4)  # 4 answers 503, then the shard
    assert fetched(f"{served.url}/{SHARD}") == (served.root / SHARD).read_bytes()
    assert waits == [0.5, 1.0, 2.0, 4.0]  # the documented default


def test_answers_that_no_retry_mends_are_one_line_at_once(served, quick_retries):
    served.status[SHARD] = (403, 1)
    with pytest.raises(DatasetError, match=f"{SHARD}: cannot fetch \\(HTTP 403"):
        fetched(f"{served.url}/{SHARD}")
    assert read_remote(f"{served.url}/nothing.json", missing_ok=True) is None
    with pytest.raises(DatasetError, match="nothing.json: not found"):
        read_remote(f"{served.url}/nothing.json")


def test_a_shard_of_another_size_or_content_than_its_manifest_lists_is_one_line(served):
    whole = (served.root / SHARD).read_bytes()
    with pytest.raises(DatasetError, match=f"{SHARD}: {len(whole)} bytes, but its manifest lists {len(whole) + 1}"):
        fetched(f"{served.url}/{SHARD}", size=len(whole) + 1)
    with pytest.raises(DatasetError, match=f"{SHARD}: its sha256 differs from its manifest's: the shard changed"):
        fetched(f"{served.url}/{SHARD}", size=len(whole), sha256="0" * 64)
    assert remote_size(f"{served.url}/{SHARD}") == len(whole)


def test_a_server_that_is_down_is_one_line_without_a_hang(served, quick_retries):
    served.stop()
    start = time.monotonic()
    with pytest.raises(DatasetError, match=f"{served.url}/manifest.json: cannot fetch after 3 tries \\(.*refused"):
        read_remote(f"{served.url}/manifest.json")
    assert time.monotonic() - start < 5


def test_a_server_that_stalls_mid_shard_is_one_line_after_the_tries_not_a_hang(served, quick_retries, monkeypatch):
    from nrc_data.loading import remote

    monkeypatch.setattr(remote, "READ_TIMEOUT_S", 0.2)
    served.stall[SHARD] = 0  # the headers, then nothing: every try times out, none brings a byte
    start = time.monotonic()
    with pytest.raises(DatasetError, match=f"{SHARD}: cannot fetch after 3 tries \\(timed out\\)"):
        fetched(f"{served.url}/{SHARD}")
    assert served.gets[SHARD] == 3 and time.monotonic() - start < 5


@pytest.mark.parametrize("scheme, package", [("s3", "s3fs"), ("gs", "gcsfs")])
def test_s3_or_gs_without_its_package_is_one_line_naming_it(scheme, package, monkeypatch):
    from fsspec.registry import _registry

    monkeypatch.setitem(sys.modules, package, None)  # as where it is not installed: import fails
    monkeypatch.delitem(_registry, scheme, raising=False)  # fsspec imports it once, then keeps it
    with pytest.raises(DatasetError) as e:
        fetched(f"{scheme}://bucket/pairs/manifest.json")
    assert str(e.value) == f"{scheme}://bucket/pairs/manifest.json: reading it needs {package} (pip install 'nrc[remote]')"


def test_s3_objects_are_fetched_and_missing_credentials_are_one_line_naming_where_they_go(s3_env, tiny_pairs,
                                                                                          monkeypatch, quick_retries):
    import s3fs

    url = s3_env.upload_tree(tiny_pairs / "train", "remote-test/train")
    assert fetched(f"{url}/pairs-000000.tar") == (tiny_pairs / "train/pairs-000000.tar").read_bytes()
    for name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        monkeypatch.delenv(name)
    s3fs.S3FileSystem.clear_instance_cache()  # the one made with credentials
    try:
        with pytest.raises(DatasetError) as e:
            fetched(f"{url}/pairs-000000.tar")
    finally:
        s3fs.S3FileSystem.clear_instance_cache()
    assert str(e.value) == (f"{url}/pairs-000000.tar: cannot fetch (no AWS credentials: set AWS_ACCESS_KEY_ID and "
                            "AWS_SECRET_ACCESS_KEY (or AWS_PROFILE) in the environment, or write them to "
                            "~/.aws/credentials)")
