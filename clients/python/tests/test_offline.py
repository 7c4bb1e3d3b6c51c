"""The SDK's parts that need no server: bundles, datasets, policies."""

import io
import json

import numpy as np
import pytest
from PIL import Image

from parl_client import bundle, dataset
from parl_client.policy import PilotNet, RidgePolicy, normalise


def png(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(array).save(out, format="PNG")
    return out.getvalue()


def test_a_bundle_reads_back_as_written():
    sem = [png(np.full((4, 8), c, dtype=np.uint8)) for c in (0, 7)]
    ins = [png(np.full((4, 8), 26001 + c, dtype=np.uint16)) for c in (0, 1)]
    data = bundle.map_bundle(4, 8, ["a", "b"], sem, ins, ["turn", "straight"])
    back = bundle.read(data)
    assert (back.height, back.width, back.frames, back.tasks) == (
        4,
        8,
        ["a", "b"],
        ["turn", "straight"],
    )
    assert [m[0] for m in back.members] == sem
    assert back.layer("semantic")[1][0, 0] == 7
    assert back.layer("instance")[1].dtype == np.uint16
    assert back.layer("instance")[1][3, 7] == 26002
    assert back.to_bytes() == data


@pytest.mark.parametrize(
    "cut, problem",
    [
        (lambda d: b"NOTABNDL" + d[8:], "magic"),
        (lambda d: d[:-3], "does not fit"),
        (lambda d: d + b"x", "after the last member"),
    ],
)
def test_a_broken_bundle_is_a_clear_error(cut, problem):
    data = bundle.map_bundle(
        2, 2, ["a"], [png(np.zeros((2, 2), np.uint8))], [png(np.zeros((2, 2), np.uint16))]
    )
    with pytest.raises(bundle.BundleError, match=problem):
        bundle.read(cut(data))


def test_a_bundle_with_a_missing_member_is_refused_before_writing():
    b = bundle.Bundle(["semantic", "instance"], 2, 2, ["a"], [[b"only one"]])
    with pytest.raises(bundle.BundleError, match="1 PNGs"):
        b.to_bytes()


def write_dataset(root, frames=6, torque=lambda i: 0.5):
    (root / "frames").mkdir(parents=True)
    (root / "semantic").mkdir()
    (root / "instance").mkdir()
    rows = ["frame,torque,task,environment"]
    for i in range(frames):
        name = f"{i:04}.png"
        (root / "frames" / name).write_bytes(png(np.full((4, 8, 3), 10 * i, np.uint8)))
        if i % 2 == 0:
            (root / "semantic" / name).write_bytes(png(np.zeros((4, 8), np.uint8)))
            (root / "instance" / name).write_bytes(png(np.zeros((4, 8), np.uint16)))
        rows.append(f"{name},{torque(i)},turn,suburb")
    (root / "labels.csv").write_text("\n".join(rows) + "\n")
    manifest = {"format": "parl-dataset", "version": 1, "height": 4, "width": 8}
    (root / "manifest.json").write_text(json.dumps(manifest))


def test_a_dataset_reads_frames_labels_and_maps(tmp_path):
    write_dataset(tmp_path, torque=lambda i: 0.1 * i)
    data = dataset.read(tmp_path)
    assert len(data.samples) == 6 and len(data.with_maps()) == 3
    assert data.samples[3].torque == pytest.approx(0.3)
    assert data.samples[2].rgb.shape == (4, 8, 3)


def test_a_dataset_error_names_the_file(tmp_path):
    write_dataset(tmp_path)
    (tmp_path / "frames" / "0003.png").write_bytes(b"not a png")
    with pytest.raises(dataset.DatasetError, match="0003.png"):
        dataset.read(tmp_path)
    (tmp_path / "manifest.json").write_text('{"format": "other"}')
    with pytest.raises(dataset.DatasetError, match="manifest.json"):
        dataset.read(tmp_path)


def test_the_ridge_policy_learns_a_torque_the_pixels_carry():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(200, 8, 16, 3), dtype=np.uint8)
    # Torque follows the brightness of the left half of the frame.
    torques = frames[:, :, :8].mean(axis=(1, 2, 3)) / 255.0
    policy = RidgePolicy.fit(frames[:150], torques[:150], l2=1e-3)
    error = np.abs(policy.predict(frames[150:]) - torques[150:]).mean()
    constant = np.abs(torques[150:] - torques[:150].mean()).mean()
    assert error < constant / 4


def naive_conv(x, weight, bias, stride):
    n, _c, h, w = x.shape
    o, _, k, _ = weight.shape
    oh, ow = (h - k) // stride + 1, (w - k) // stride + 1
    out = np.zeros((n, o, oh, ow), np.float32)
    for y in range(oh):
        for z in range(ow):
            patch = x[:, :, y * stride : y * stride + k, z * stride : z * stride + k]
            out[:, :, y, z] = np.tensordot(patch, weight, axes=([1, 2, 3], [1, 2, 3])) + bias
    return out


def test_pilotnet_inference_is_the_convolution_stack_it_names():
    rng = np.random.default_rng(1)
    tensors = {
        "conv.0.weight": rng.normal(size=(4, 3, 3, 3)).astype(np.float32) * 0.3,
        "conv.0.bias": rng.normal(size=4).astype(np.float32) * 0.1,
        "conv.1.weight": rng.normal(size=(5, 4, 3, 3)).astype(np.float32) * 0.3,
        "conv.1.bias": rng.normal(size=5).astype(np.float32) * 0.1,
        "fc.0.weight": rng.normal(size=(6, 5 * 1 * 5)).astype(np.float32) * 0.2,
        "fc.0.bias": rng.normal(size=6).astype(np.float32) * 0.1,
        "fc.1.weight": rng.normal(size=(1, 6)).astype(np.float32) * 0.2,
        "fc.1.bias": np.zeros(1, np.float32),
    }
    frames = rng.integers(0, 256, size=(3, 7, 15, 3), dtype=np.uint8)
    x = normalise(frames)
    x = np.maximum(naive_conv(x, tensors["conv.0.weight"], tensors["conv.0.bias"], 2), 0)
    x = np.maximum(naive_conv(x, tensors["conv.1.weight"], tensors["conv.1.bias"], 1), 0)
    x = np.maximum(x.reshape(3, -1) @ tensors["fc.0.weight"].T + tensors["fc.0.bias"], 0)
    expected = (x @ tensors["fc.1.weight"].T + tensors["fc.1.bias"])[:, 0] + 0.5
    got = PilotNet(tensors, (2, 1)).predict(frames)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="2 convolutions"):
        PilotNet(tensors, (2, 2, 1))
