"""A loopback S3 API for tests: moto's standalone server on 127.0.0.1 (a free port), stopped at the end.

Only loopback addresses are used; the credentials are dummies. ``s3_env`` points s3fs (botocore) at the server
through the environment (``AWS_ENDPOINT_URL``), the way a user points lyftprep at MinIO or another S3 API.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator

DUMMY_ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_SESSION_TOKEN": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
}


@contextlib.contextmanager
def moto_server(start_timeout_s: float = 30.0) -> Iterator[str]:
    """A running moto S3 server (``python -m moto.server``, its own process: it does not compete with the test
    for the GIL) on 127.0.0.1 and a free port; yields its endpoint URL. Stopped (and waited for) at the end."""
    import copy

    import fsspec.config

    from lyftprep.cache import remote

    saved = copy.deepcopy(fsspec.config.conf)
    try:
        with loopback_process(lambda port: ["-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              "moto's server", start_timeout_s) as url:  # fmt: skip
            yield url
    finally:  # the caches opened against this server put their endpoint into fsspec's process-wide defaults
        fsspec.config.conf.clear()
        fsspec.config.conf.update(saved)
        remote._INSTALLED.clear()


PIDS: dict[str, int] = {}  # URL -> pid of each running loopback_process (benchmarks read their CPU time)


@contextlib.contextmanager
def loopback_process(args, what: str, start_timeout_s: float = 30.0) -> Iterator[str]:
    """``python <args(port)>`` serving on 127.0.0.1 and a free port; yields its URL once it accepts connections.
    Stopped (and waited for) at the end."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # for `-m tests.…`
    proc = subprocess.Popen(
        [sys.executable, *args(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=root
    )
    try:
        deadline = time.monotonic() + start_timeout_s
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"{what} did not start on 127.0.0.1:{port}") from None
                time.sleep(0.05)
        url = f"http://127.0.0.1:{port}"
        PIDS[url] = proc.pid
        yield url
    finally:
        PIDS.pop(f"http://127.0.0.1:{port}", None)
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def new_bucket(endpoint: str) -> str:
    """Create a fresh bucket on the server; returns its name."""
    import boto3

    name = f"lyftprep-{uuid.uuid4().hex[:12]}"
    boto3.client("s3", endpoint_url=endpoint, **_creds()).create_bucket(Bucket=name)
    return name


def _creds() -> dict:
    return {
        "aws_access_key_id": DUMMY_ENV["AWS_ACCESS_KEY_ID"],
        "aws_secret_access_key": DUMMY_ENV["AWS_SECRET_ACCESS_KEY"],
        "region_name": DUMMY_ENV["AWS_DEFAULT_REGION"],
    }


def objects(endpoint: str, bucket: str, prefix: str = "") -> dict[str, bytes]:
    """{key relative to ``prefix``: bytes} of every object under ``prefix``."""
    import boto3

    client = boto3.client("s3", endpoint_url=endpoint, **_creds())
    out = {}
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
        for item in page.get("Contents", []):
            key = item["Key"]
            out[key[len(prefix) :].lstrip("/")] = client.get_object(Bucket=bucket, Key=key)["Body"].read()
    return out


def keys(endpoint: str, bucket: str, prefix: str = "") -> list[str]:
    """Every key under ``prefix``, relative to it (a listing; no object is read)."""
    import boto3

    client = boto3.client("s3", endpoint_url=endpoint, **_creds())
    out = []
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
        out += [item["Key"][len(prefix) :].lstrip("/") for item in page.get("Contents", [])]
    return out


def put_object(endpoint: str, bucket: str, key: str, data: bytes) -> None:
    import boto3

    boto3.client("s3", endpoint_url=endpoint, **_creds()).put_object(Bucket=bucket, Key=key, Body=data)


def digest(blobs: dict[str, bytes], under: str = "sources") -> dict[str, str]:
    """sha256 of each object under ``under/``, by path relative to it (as ``cache_digest`` of a local cache)."""
    import hashlib

    return {k[len(under) + 1 :]: hashlib.sha256(v).hexdigest() for k, v in blobs.items() if k.startswith(f"{under}/")}


def point_at(mp, endpoint: str, local_cache: str) -> None:
    """The environment a user sets for an S3-compatible endpoint, and where local copies go."""
    for k, v in DUMMY_ENV.items():
        mp.setenv(k, v)
    mp.setenv("AWS_ENDPOINT_URL", endpoint)
    mp.setenv("LYFTPREP_LOCAL_CACHE", local_cache)
    mp.setenv("LYFTPREP_LOCK_TTL_S", "2")  # a killed build's lock is taken over within seconds


class S3:
    """One bucket of the server, and the cache prefix in it."""

    def __init__(self, endpoint: str, bucket: str) -> None:
        self.endpoint, self.bucket = endpoint, bucket

    def url(self, prefix: str = "cache") -> str:
        return f"s3://{self.bucket}/{prefix}"

    def objects(self, prefix: str = "cache") -> dict[str, bytes]:
        return objects(self.endpoint, self.bucket, prefix)

    def keys(self, prefix: str = "cache") -> list[str]:
        return keys(self.endpoint, self.bucket, prefix)

    def sizes(self, prefix: str = "cache") -> dict[str, int]:
        """{key relative to ``prefix``: bytes} of every object under it (a listing; no object is read)."""
        import boto3

        client = boto3.client("s3", endpoint_url=self.endpoint, **_creds())
        out = {}
        for page in client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=prefix):
            out.update({item["Key"][len(prefix) :].lstrip("/"): int(item["Size"]) for item in page.get("Contents", [])})
        return out

    def get(self, key: str, prefix: str = "cache") -> bytes:
        import boto3

        client = boto3.client("s3", endpoint_url=self.endpoint, **_creds())
        return client.get_object(Bucket=self.bucket, Key=f"{prefix}/{key}")["Body"].read()

    def put(self, key: str, data: bytes, prefix: str = "cache") -> None:
        put_object(self.endpoint, self.bucket, f"{prefix}/{key}", data)
