"""Artifact transfers: chunked uploads and downloads that resume where a broken
stream stopped and check the content's SHA-256 end to end (docs/contract.md,
"Artifacts")."""

from __future__ import annotations

import hashlib
import io
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import grpc

from ._proto.parl.v1 import artifact_pb2 as artifact

#: Largest content bytes in one stream message (the server refuses more).
MAX_CHUNK_BYTES = 1 << 20

#: Status codes after which the same transfer may succeed from where it
#: stopped (as the Rust client's): a dropped or reset stream, a server
#: restart, the server's deadline or its minimum-rate rule (ABORTED). A
#: refusal (size cap, quota, bad content, permission) is raised at once.
RESUMABLE = frozenset(
    {
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.CANCELLED,
        grpc.StatusCode.UNKNOWN,
        grpc.StatusCode.ABORTED,
        grpc.StatusCode.DEADLINE_EXCEEDED,
    }
)

Content = bytes | bytearray | memoryview | str | os.PathLike
#: Called with (bytes done, bytes in all) as a transfer advances.
Progress = Callable[[int, int], None]


class IntegrityError(Exception):
    """Downloaded bytes do not match the artifact's size or SHA-256."""


@dataclass
class RetryPolicy:
    """How often a broken transfer is resumed, and how long to wait between tries."""

    attempts: int = 8
    first_wait_s: float = 0.2
    max_wait_s: float = 5.0

    def waits(self) -> Iterator[float]:
        wait = self.first_wait_s
        for _ in range(self.attempts - 1):
            yield wait
            wait = min(wait * 2, self.max_wait_s)


def _wait_or_raise(waits: Iterator[float], error: grpc.RpcError) -> None:
    """Sleeps before the next try of a resumable failure; raises `error` when
    it is not resumable or the tries are used up."""
    wait = next(waits, None)
    if error.code() not in RESUMABLE or wait is None:
        raise error
    time.sleep(wait)


def _open(content: Content) -> tuple[BinaryIO, int]:
    if isinstance(content, (bytes, bytearray, memoryview)):
        data = bytes(content)
        return io.BytesIO(data), len(data)
    path = Path(content)
    return path.open("rb"), path.stat().st_size


def sha256_of(content: Content) -> str:
    """Lowercase hex SHA-256 of bytes or of a file, read a chunk at a time."""
    source, _ = _open(content)
    digest = hashlib.sha256()
    with source:
        for block in iter(lambda: source.read(MAX_CHUNK_BYTES), b""):
            digest.update(block)
    return digest.hexdigest()


def _messages(
    source: BinaryIO, header: artifact.UploadHeader, progress: Progress | None
) -> Iterator[artifact.UploadRequest]:
    yield artifact.UploadRequest(header=header)
    source.seek(header.offset)
    sent = header.offset
    if progress:
        progress(sent, header.total_size)
    for block in iter(lambda: source.read(MAX_CHUNK_BYTES), b""):
        yield artifact.UploadRequest(chunk=block)
        sent += len(block)
        if progress:
            progress(sent, header.total_size)


def upload(
    stub,
    metadata,
    content: Content,
    kind: int,
    round_id: int = 0,
    retry: RetryPolicy | None = None,
    progress: Progress | None = None,
) -> artifact.ArtifactInfo:
    """Uploads `content` (bytes or a file path) as an artifact of `kind`.

    Asks the server how far an earlier try got (`GetUploadStatus`) and sends
    only the rest; content already committed is not sent again. A resumable
    failure (see `RESUMABLE`) is retried from the server's committed offset;
    any other status is raised as `grpc.RpcError`. `progress` is called with
    the offset each try starts from, then after every chunk.
    """
    retry = retry or RetryPolicy()
    sha = sha256_of(content)
    waits = retry.waits()
    while True:
        source, size = _open(content)
        try:
            with source:
                status = stub.GetUploadStatus(
                    artifact.GetUploadStatusRequest(sha256=sha, kind=kind, round_id=round_id),
                    metadata=metadata,
                )
                if status.committed:
                    if progress:
                        progress(size, size)
                    return stub.GetArtifact(
                        artifact.GetArtifactRequest(sha256=sha), metadata=metadata
                    )
                offset = status.committed_offset if status.total_size == size else 0
                header = artifact.UploadHeader(
                    kind=kind, round_id=round_id, total_size=size, sha256=sha, offset=offset
                )
                reply = stub.UploadArtifact(_messages(source, header, progress), metadata=metadata)
        except grpc.RpcError as e:
            _wait_or_raise(waits, e)
            continue
        if reply.artifact.sha256 != sha:
            raise IntegrityError(f"the server committed {reply.artifact.sha256} for content {sha}")
        return reply.artifact


def download(
    stub,
    metadata,
    sha256: str,
    retry: RetryPolicy | None = None,
    progress: Progress | None = None,
    partial: bytes = b"",
) -> bytes:
    """The bytes of artifact `sha256`, resumed from the last byte received when
    a stream breaks, checked against the artifact's size and SHA-256.

    `partial` is what an earlier, interrupted download kept: only the rest is
    fetched, and the whole is checked.
    """
    retry = retry or RetryPolicy()
    waits = retry.waits()
    received = bytearray(partial)
    size: int | None = None
    while True:
        try:
            stream = stub.DownloadArtifact(
                artifact.DownloadRequest(sha256=sha256, offset=len(received)),
                metadata=metadata,
            )
            for message in stream:
                if message.HasField("info"):
                    size = message.info.size
                elif message.HasField("chunk"):
                    received.extend(message.chunk)
                    if size is not None and len(received) > size:
                        raise IntegrityError(
                            f"artifact {sha256}: more than its {size} bytes arrived"
                        )
                    if progress and size is not None:
                        progress(len(received), size)
            break
        except grpc.RpcError as e:
            _wait_or_raise(waits, e)
    if size is None or len(received) != size:
        raise IntegrityError(f"artifact {sha256}: {len(received)} bytes of {size} arrived")
    actual = hashlib.sha256(received).hexdigest()
    if actual != sha256:
        raise IntegrityError(f"artifact {sha256}: the bytes received hash to {actual}")
    return bytes(received)
