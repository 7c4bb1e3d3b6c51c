"""The SDK against a real `parl-server`: set PARL_TEST_SERVER (http://HOST:PORT)
and PARL_TEST_ENROLLMENT_KEY. `tests/python_robot.rs` starts a server on
loopback and runs this file with both set (and PARL_TEST_REQUIRE_SERVER=1,
which turns the skip into a failure)."""

import hashlib
import os
import time

import grpc
import numpy as np
import pytest
from safetensors.numpy import save

from parl_client import ArtifactKind, IntegrityError, Robot, open_channel
from parl_client._proto.parl.v1 import artifact_pb2
from parl_client.transfer import MAX_CHUNK_BYTES

SERVER = os.environ.get("PARL_TEST_SERVER")
if not SERVER and os.environ.get("PARL_TEST_REQUIRE_SERVER") == "1":
    raise RuntimeError("PARL_TEST_REQUIRE_SERVER=1 but PARL_TEST_SERVER is not set")
pytestmark = pytest.mark.skipif(not SERVER, reason="PARL_TEST_SERVER is not set")
KIND = ArtifactKind.ARTIFACT_KIND_LOCAL_POLICY


@pytest.fixture
def robot():
    channel = open_channel(SERVER)
    yield Robot.register(channel, os.environ["PARL_TEST_ENROLLMENT_KEY"], "python-sdk-test")
    channel.close()


def policy_bytes(seed: int) -> bytes:
    """A structurally valid safetensors file of about 3.2 MB: four chunks."""
    weights = np.random.default_rng(seed).normal(size=800_000).astype(np.float32)
    return save({"weight": weights})


def test_register_and_who_am_i(robot):
    me = robot.who_am_i()
    assert me.client_id == robot.client_id > 0 and me.name == "python-sdk-test"


def test_a_wrong_enrollment_key_is_unauthenticated():
    with open_channel(SERVER) as channel, pytest.raises(grpc.RpcError) as e:
        Robot.register(channel, "not the key", "intruder")
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED


def test_an_upload_round_trips_and_a_second_one_sends_nothing(robot):
    data = policy_bytes(1)
    info = robot.upload(data, KIND)
    assert info.sha256 == hashlib.sha256(data).hexdigest() and info.size == len(data)
    assert robot.download(info.sha256) == data
    seen = []
    again = robot.upload(data, KIND, progress=lambda done, total: seen.append(done))
    assert again.sha256 == info.sha256 and seen == [len(data)]


def test_a_broken_upload_resumes_from_the_servers_offset(robot):
    data = policy_bytes(2)
    sha = hashlib.sha256(data).hexdigest()
    header = artifact_pb2.UploadHeader(kind=KIND, total_size=len(data), sha256=sha, offset=0)

    def two_chunks_then_break():
        yield artifact_pb2.UploadRequest(header=header)
        for i in range(2):
            yield artifact_pb2.UploadRequest(
                chunk=data[i * MAX_CHUNK_BYTES : (i + 1) * MAX_CHUNK_BYTES]
            )
        time.sleep(0.5)
        raise ConnectionError("the robot's link dropped")

    with pytest.raises(grpc.RpcError):
        robot.stub.UploadArtifact(two_chunks_then_break(), metadata=robot.metadata)
    status_request = artifact_pb2.GetUploadStatusRequest(sha256=sha, kind=KIND)
    deadline = time.monotonic() + 10
    while robot.stub.GetUploadStatus(status_request, metadata=robot.metadata).committed_offset == 0:
        assert time.monotonic() < deadline, "the broken upload kept no chunk"
        time.sleep(0.05)
    kept = robot.stub.GetUploadStatus(status_request, metadata=robot.metadata).committed_offset
    starts = []
    info = robot.upload(data, KIND, progress=lambda done, total: starts.append(done))
    assert starts[0] == kept > 0
    assert info.sha256 == sha
    assert robot.download(sha) == data


def test_a_download_resumes_from_what_it_kept_and_checks_the_whole(robot):
    data = policy_bytes(3)
    sha = robot.upload(data, KIND).sha256
    kept = data[: MAX_CHUNK_BYTES + 12345]
    assert robot.download(sha, partial=kept) == data
    corrupted = b"\0" + kept[1:]
    with pytest.raises(IntegrityError, match="hash to"):
        robot.download(sha, partial=corrupted)


def test_another_robots_artifact_is_permission_denied(robot):
    sha = robot.upload(policy_bytes(4), KIND).sha256
    with open_channel(SERVER) as channel:
        other = Robot.register(channel, os.environ["PARL_TEST_ENROLLMENT_KEY"], "other")
        with pytest.raises(grpc.RpcError) as e:
            other.download(sha)
    assert e.value.code() == grpc.StatusCode.PERMISSION_DENIED
