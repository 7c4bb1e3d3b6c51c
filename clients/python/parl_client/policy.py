"""Steering policies in NumPy.

* `RidgePolicy`: a small policy a robot can train on its own frames in a
  second (ridge regression from down-sampled pixels to torque), used to label
  the cloud's painted frames.
* `PilotNet`: inference of the policy the cloud sends back (ASSISTED_POLICY),
  the network of `dat/src/policy.rs`: frames enter as ``pixel / 127.5 - 1``,
  convolutions without padding with ReLU, fully connected layers with ReLU
  but the last, torque = output + 0.5.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

#: Convolution strides of PARL's named policies (`PolicyConfig::preset` in
#: `dat/src/policy.rs`); kernels and channels come from the weights.
POLICY_STRIDES: dict[str, Sequence[int]] = {
    "pilotnet": (2, 2, 2, 1, 1),
    "tiny": (2, 2, 1),
}


def policy_preset_of(config) -> str:
    """The policy a round's config runs: its `policy_preset`, else its model
    preset's own (the `tiny` model preset runs the tiny policy, the others PilotNet)."""
    if config.policy_preset:
        return config.policy_preset
    return "tiny" if config.model_preset == "tiny" else "pilotnet"


def normalise(frames: np.ndarray) -> np.ndarray:
    """(n, h, w, 3) uint8 → (n, 3, h, w) float32 in [-1, 1]."""
    return (frames.astype(np.float32) / 127.5 - 1.0).transpose(0, 3, 1, 2)


class PilotNet:
    """Forward pass of a PARL policy from its safetensors tensors
    (``conv.{i}.weight|bias``, ``fc.{i}.weight|bias``)."""

    def __init__(self, tensors: Mapping[str, np.ndarray], strides: Sequence[int]):
        convs = sum(1 for k in tensors if k.startswith("conv.") and k.endswith(".weight"))
        fcs = sum(1 for k in tensors if k.startswith("fc.") and k.endswith(".weight"))
        if convs != len(strides):
            raise ValueError(f"{convs} convolutions in the policy, {len(strides)} strides given")
        if fcs == 0:
            raise ValueError("the policy has no fully connected layer")
        self.convs = [
            (tensors[f"conv.{i}.weight"], tensors[f"conv.{i}.bias"], s)
            for i, s in enumerate(strides)
        ]
        self.fcs = [(tensors[f"fc.{i}.weight"], tensors[f"fc.{i}.bias"]) for i in range(fcs)]

    def predict(self, frames: np.ndarray) -> np.ndarray:
        """(n, h, w, 3) uint8 frames → (n,) torques."""
        x = normalise(frames)
        for weight, bias, stride in self.convs:
            k = weight.shape[-1]
            windows = sliding_window_view(x, (k, k), axis=(2, 3))[:, :, ::stride, ::stride]
            x = np.einsum("nchwij,ocij->nohw", windows, weight, optimize=True)
            x = np.maximum(x + bias[None, :, None, None], 0.0)
        x = x.reshape(x.shape[0], -1)
        for i, (weight, bias) in enumerate(self.fcs):
            x = x @ weight.T + bias
            if i < len(self.fcs) - 1:
                x = np.maximum(x, 0.0)
        return x[:, 0] + 0.5


@dataclass
class RidgePolicy:
    """Torque = features · w + b, features the frame's grey pixels averaged
    over `pool`×`pool` blocks, fitted in closed form with an L2 penalty."""

    weights: np.ndarray
    bias: float
    pool: int

    @staticmethod
    def features(frames: np.ndarray, pool: int) -> np.ndarray:
        grey = frames.astype(np.float32).mean(axis=3) / 255.0
        n, h, w = grey.shape
        h, w = h - h % pool, w - w % pool
        blocks = grey[:, :h, :w].reshape(n, h // pool, pool, w // pool, pool)
        return blocks.mean(axis=(2, 4)).reshape(n, -1)

    @classmethod
    def fit(cls, frames: np.ndarray, torques: np.ndarray, pool: int = 2, l2: float = 1.0):
        x = cls.features(frames, pool)
        mean = x.mean(axis=0)
        xc, target = x - mean, torques.astype(np.float64) - torques.mean()
        gram = xc.T @ xc + l2 * np.eye(x.shape[1])
        weights = np.linalg.solve(gram, xc.T @ target)
        bias = float(torques.mean() - mean @ weights)
        return cls(weights.astype(np.float32), bias, pool)

    def predict(self, frames: np.ndarray) -> np.ndarray:
        """(n, h, w, 3) uint8 frames → (n,) torques clamped to [0, 1]."""
        raw = self.features(frames, self.pool) @ self.weights + self.bias
        return np.clip(raw, 0.0, 1.0)


def mean_absolute_error(predicted: np.ndarray, truth: np.ndarray) -> float:
    return float(np.abs(np.asarray(predicted, dtype=np.float64) - truth).mean())
