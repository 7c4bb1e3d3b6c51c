"""A robot's recorded frames in PARL's own directory format (`sim/src/dataset/ours.rs`):

DIR/manifest.json       {"format": "parl-dataset", "version": 1, "height", "width", ...}
DIR/labels.csv          frame,torque,task,environment
DIR/frames/NAME.png     RGB
DIR/semantic/NAME.png   8-bit class ids (optional per frame)
DIR/instance/NAME.png   16-bit instance ids (optional per frame)
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

FORMAT = "parl-dataset"
VERSION = 1


class DatasetError(ValueError):
    """A dataset directory that cannot be read; the message names the file."""


@dataclass
class Sample:
    name: str
    #: (h, w, 3) uint8.
    rgb: np.ndarray
    #: Steering torque in [0, 1] (0.5 straight); None when unlabelled.
    torque: float | None
    task: str
    #: The PNG bytes of the frame's maps as stored, when it has both.
    semantic_png: bytes | None
    instance_png: bytes | None


@dataclass
class Dataset:
    height: int
    width: int
    samples: list[Sample]

    def labelled(self) -> list[Sample]:
        return [s for s in self.samples if s.torque is not None]

    def with_maps(self) -> list[Sample]:
        return [
            s for s in self.samples if s.semantic_png is not None and s.instance_png is not None
        ]


def read(directory) -> Dataset:
    root = Path(directory)
    manifest_path = root / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{manifest_path}: {e}") from e
    if manifest.get("format") != FORMAT or int(manifest.get("version", 0)) > VERSION:
        raise DatasetError(
            f"{manifest_path}: not a {FORMAT} dataset of version <= {VERSION} "
            f"(format {manifest.get('format')!r}, version {manifest.get('version')!r})"
        )
    height, width = int(manifest["height"]), int(manifest["width"])
    labels_path = root / "labels.csv"
    samples = []
    try:
        with labels_path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise DatasetError(f"{labels_path}: {e}") from e
    for line, row in enumerate(rows, start=2):
        name = row.get("frame") or ""
        frame_path = root / "frames" / name
        try:
            rgb = np.asarray(Image.open(frame_path).convert("RGB"), dtype=np.uint8)
        except OSError as e:
            raise DatasetError(f"{frame_path} (labels.csv line {line}): {e}") from e
        if rgb.shape[:2] != (height, width):
            raise DatasetError(
                f"{frame_path}: {rgb.shape[1]}x{rgb.shape[0]} pixels, the manifest says "
                f"{width}x{height}"
            )
        torque_text = (row.get("torque") or "").strip()
        try:
            torque = float(torque_text) if torque_text else None
        except ValueError as e:
            raise DatasetError(f"{labels_path} line {line}: torque {torque_text!r}") from e
        semantic, instance = root / "semantic" / name, root / "instance" / name
        has_maps = semantic.is_file() and instance.is_file()
        samples.append(
            Sample(
                name=name,
                rgb=rgb,
                torque=torque,
                task=(row.get("task") or "").strip(),
                semantic_png=semantic.read_bytes() if has_maps else None,
                instance_png=instance.read_bytes() if has_maps else None,
            )
        )
    return Dataset(height, width, samples)
