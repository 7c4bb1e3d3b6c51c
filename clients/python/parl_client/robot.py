"""A robot's connection to a PARL server: registration, rounds, leased work,
labels, artifacts and the assisted policy, over the `parl.v1.Parl` service."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from urllib.parse import urlparse

import grpc
import numpy as np

from . import transfer
from ._proto.parl.v1 import artifact_pb2 as artifact
from ._proto.parl.v1 import parl_pb2, parl_pb2_grpc
from ._proto.parl.v1 import round_pb2 as round_

ArtifactKind = artifact.ArtifactKind
WorkKind = round_.WorkKind
RoundStage = round_.RoundStage
#: Stages a round never leaves.
TERMINAL = (round_.ROUND_STAGE_CLOSED, round_.ROUND_STAGE_FAILED)


def open_channel(url: str, ca_cert: Path | None = None) -> grpc.Channel:
    """A channel to ``http://host:port`` (plain) or ``https://host:port`` (TLS,
    verified against `ca_cert` when given, the system roots otherwise)."""
    parsed = urlparse(url)
    if parsed.scheme not in ("http", "https") or not parsed.hostname or not parsed.port:
        raise ValueError(f"server URL {url!r}: expected http://HOST:PORT or https://HOST:PORT")
    target = f"{parsed.hostname}:{parsed.port}"
    # The server takes chunks of up to 1 MiB plus framing.
    options = [
        ("grpc.max_receive_message_length", 8 << 20),
        ("grpc.max_send_message_length", 8 << 20),
    ]
    if parsed.scheme == "http":
        return grpc.insecure_channel(target, options=options)
    roots = Path(ca_cert).read_bytes() if ca_cert else None
    return grpc.secure_channel(target, grpc.ssl_channel_credentials(roots), options=options)


class Robot:
    """One robot identity on a server. Every call carries its bearer token."""

    def __init__(self, channel: grpc.Channel, token: str, client_id: int = 0):
        self.channel = channel
        self.stub = parl_pb2_grpc.ParlStub(channel)
        self.token = token
        self.client_id = client_id
        self.metadata = (("authorization", f"Bearer {token}"),)
        self.retry = transfer.RetryPolicy()

    @classmethod
    def register(cls, channel: grpc.Channel, enrollment_key: str, name: str) -> Robot:
        """Enrols a new robot with the fleet's enrollment key. The token it
        returns cannot be recovered from the server: keep it (`save`)."""
        reply = parl_pb2_grpc.ParlStub(channel).Register(
            parl_pb2.RegisterRequest(enrollment_key=enrollment_key, name=name)
        )
        return cls(channel, reply.token, reply.client_id)

    def save(self, path: Path) -> None:
        """Writes the identity to `path`, readable by the owner only."""
        path = Path(path)
        path.touch(mode=0o600)
        path.chmod(0o600)
        path.write_text(json.dumps({"client_id": self.client_id, "token": self.token}))

    @classmethod
    def load(cls, channel: grpc.Channel, path: Path) -> Robot:
        state = json.loads(Path(path).read_text())
        return cls(channel, state["token"], int(state["client_id"]))

    # Rounds and work.

    def who_am_i(self) -> parl_pb2.WhoAmIResponse:
        return self.stub.WhoAmI(parl_pb2.WhoAmIRequest(), metadata=self.metadata)

    def join_round(self, round_id: int) -> round_.Round:
        reply = self.stub.JoinRound(
            round_.JoinRoundRequest(round_id=round_id), metadata=self.metadata
        )
        return reply.round

    def get_round(self, round_id: int) -> round_.Round:
        return self.stub.GetRound(
            parl_pb2.GetRoundRequest(round_id=round_id), metadata=self.metadata
        )

    def poll_work(self, round_id: int) -> tuple[round_.WorkItem | None, float]:
        """Leases at most one item now: (item or None, seconds to wait before
        the next poll when there was none)."""
        reply = self.stub.PollWork(
            round_.PollWorkRequest(round_id=round_id), metadata=self.metadata
        )
        item = reply.item if reply.HasField("item") else None
        return item, reply.retry_after_ms / 1000.0

    def work(self, round_id: int, idle_check_s: float = 2.0) -> Iterator[round_.WorkItem]:
        """Leased items of the round as they come, until the round is CLOSED or
        FAILED (then `get_round` says which)."""
        last_check = 0.0
        while True:
            item, wait = self.poll_work(round_id)
            if item is not None:
                yield item
                continue
            if time.monotonic() - last_check >= idle_check_s:
                last_check = time.monotonic()
                if self.get_round(round_id).stage in TERMINAL:
                    return
            time.sleep(max(wait, 0.05))

    def complete(self, item: round_.WorkItem, outputs: Sequence[str] = (), result=None):
        return self.stub.CompleteWork(
            round_.CompleteWorkRequest(
                work_id=item.id,
                outputs=list(outputs),
                result_json=json.dumps(result if result is not None else {}),
            ),
            metadata=self.metadata,
        ).item

    def fail(self, item: round_.WorkItem, reason: str, permanent: bool = False):
        return self.stub.FailWork(
            round_.FailWorkRequest(work_id=item.id, reason=reason, permanent=permanent),
            metadata=self.metadata,
        ).item

    def submit_labels(self, item: round_.WorkItem, torques: Sequence[float]) -> int:
        """Answers a LABEL item, torque `i` for frame `i` of its image set; the
        number of labels the server stored."""
        labels = [
            round_.Label(frame_index=i, torque=float(np.clip(t, 0.0, 1.0)))
            for i, t in enumerate(torques)
        ]
        reply = self.stub.SubmitLabels(
            round_.SubmitLabelsRequest(work_id=item.id, labels=labels), metadata=self.metadata
        )
        return reply.accepted

    # Artifacts.

    def upload(self, content, kind: int, round_id: int = 0, progress=None) -> artifact.ArtifactInfo:
        """Uploads bytes or a file (resumed, SHA-256 checked); see `transfer.upload`."""
        return transfer.upload(
            self.stub, self.metadata, content, kind, round_id, self.retry, progress
        )

    def download(self, sha256: str, progress=None, partial: bytes = b"") -> bytes:
        """An artifact's bytes (resumed, size and SHA-256 checked); see `transfer.download`."""
        return transfer.download(self.stub, self.metadata, sha256, self.retry, progress, partial)

    def artifact(self, sha256: str) -> artifact.ArtifactInfo:
        return self.stub.GetArtifact(
            artifact.GetArtifactRequest(sha256=sha256), metadata=self.metadata
        )

    def input_of_kind(self, item: round_.WorkItem, kind: int) -> str:
        """The first input of `item` stored as `kind`."""
        for sha in item.inputs:
            if self.artifact(sha).kind == kind:
                return sha
        raise LookupError(
            f"work item {item.id} has no {ArtifactKind.Name(kind)} input ({list(item.inputs)})"
        )

    def fetch_assisted_policy(self, item: round_.WorkItem) -> tuple[str, dict]:
        """The ASSISTED_POLICY a FINE_TUNE item hands out: its SHA-256 and its
        tensors as NumPy arrays by name."""
        from safetensors.numpy import load

        sha = self.input_of_kind(item, ArtifactKind.ARTIFACT_KIND_ASSISTED_POLICY)
        return sha, load(self.download(sha))
