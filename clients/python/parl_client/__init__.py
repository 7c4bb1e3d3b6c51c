"""Python robot SDK for PARL (Peer-Assisted Robotic Learning).

`Robot` speaks the `parl.v1.Parl` service (stubs generated from the
repository's `proto/` with grpcio-tools); `transfer` moves artifacts in
resumable, SHA-256-checked chunks; `bundle` reads and writes map bundles;
`dataset` reads PARL's dataset directories; `policy` holds NumPy policies
(a ridge regressor, inference of the assisted PilotNet); `numpy_robot` is a
whole robot built from them.
"""

from .robot import ArtifactKind, Robot, RoundStage, WorkKind, open_channel
from .transfer import IntegrityError, RetryPolicy

__all__ = [
    "ArtifactKind",
    "IntegrityError",
    "RetryPolicy",
    "Robot",
    "RoundStage",
    "WorkKind",
    "open_channel",
]
