"""The map bundle (kinds MAP_BUNDLE, AUGMENTED_MAP_SET, GENERATED_IMAGE_SET):
the format `proto/src/bundle.rs` defines, read and written.

Layout, integers little-endian: ``b"PARLBNDL"``, ``u32`` index length, the
JSON index, then per frame and per layer in index order a ``u32`` length and
one PNG.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from PIL import Image

MAGIC = b"PARLBNDL"
VERSION = 1
MAX_INDEX_BYTES = 1 << 20
MAX_MEMBER_BYTES = 16 << 20
#: Layers a bundle may hold: 8-bit class ids, 16-bit Cityscapes instance ids
#: (``class_id * 1000 + k``), 8-bit RGB generated frames.
LAYERS = ("semantic", "instance", "image")


class BundleError(ValueError):
    """Bytes that are not a well-formed bundle."""


@dataclass
class Bundle:
    """A bundle's index and, per frame, one PNG per layer."""

    layers: list[str]
    height: int
    width: int
    frames: list[str]
    members: list[list[bytes]]
    tasks: list[str] = field(default_factory=list)
    #: The index's other fields (e.g. ``source`` of an augmented map set), kept as read.
    extra: dict[str, object] = field(default_factory=dict)

    def index(self) -> dict:
        index = {
            "version": VERSION,
            "layers": self.layers,
            "height": self.height,
            "width": self.width,
            "frames": self.frames,
            **self.extra,
        }
        if self.tasks:
            index["tasks"] = self.tasks
        return index

    def to_bytes(self) -> bytes:
        if len(self.members) != len(self.frames):
            raise BundleError(f"{len(self.frames)} frame names for {len(self.members)} frames")
        unknown = [l for l in self.layers if l not in LAYERS]
        if unknown:
            raise BundleError(f"unknown layers {unknown} (known: {', '.join(LAYERS)})")
        if self.tasks and len(self.tasks) != len(self.frames):
            raise BundleError(f"{len(self.tasks)} task tags for {len(self.frames)} frames")
        index = json.dumps(self.index(), separators=(",", ":")).encode()
        if len(index) > MAX_INDEX_BYTES:
            raise BundleError(f"index of {len(index)} bytes (at most {MAX_INDEX_BYTES})")
        out = io.BytesIO()
        out.write(MAGIC)
        out.write(struct.pack("<I", len(index)))
        out.write(index)
        for name, pngs in zip(self.frames, self.members):
            if len(pngs) != len(self.layers):
                raise BundleError(f"frame {name}: {len(pngs)} PNGs for layers {self.layers}")
            for png in pngs:
                if len(png) > MAX_MEMBER_BYTES:
                    raise BundleError(f"frame {name}: a PNG of {len(png)} bytes")
                out.write(struct.pack("<I", len(png)))
                out.write(png)
        return out.getvalue()

    def layer(self, name: str) -> list[np.ndarray]:
        """Every frame's `name` layer decoded: (h, w, 3) uint8 for ``image``,
        (h, w) uint8 for ``semantic``, (h, w) uint16 for ``instance``."""
        if name not in self.layers:
            raise BundleError(f"no {name} layer (layers: {self.layers})")
        at = self.layers.index(name)
        return [decode_png(pngs[at], name) for pngs in self.members]


def read(data: bytes) -> Bundle:
    """Parses a whole bundle, checking its framing."""
    if data[:8] != MAGIC:
        raise BundleError("not a PARL bundle (bad magic)")
    view = memoryview(data)
    pos = 8

    def take_len(what: str, limit: int) -> int:
        nonlocal pos
        if pos + 4 > len(data):
            raise BundleError(f"truncated before {what}")
        (n,) = struct.unpack_from("<I", data, pos)
        pos += 4
        if n > limit or pos + n > len(data):
            raise BundleError(f"{what} of {n} bytes does not fit")
        return n

    n = take_len("the index", MAX_INDEX_BYTES)
    index = json.loads(bytes(view[pos : pos + n]))
    pos += n
    layers, frames = list(index.pop("layers")), list(index.pop("frames"))
    index.pop("version", None)
    height, width = int(index.pop("height")), int(index.pop("width"))
    tasks = list(index.pop("tasks", []))
    members = []
    for name in frames:
        pngs = []
        for layer in layers:
            m = take_len(f"frame {name} ({layer})", MAX_MEMBER_BYTES)
            pngs.append(bytes(view[pos : pos + m]))
            pos += m
        members.append(pngs)
    if pos != len(data):
        raise BundleError(f"{len(data) - pos} bytes after the last member")
    return Bundle(layers, height, width, frames, members, tasks, index)


def decode_png(png: bytes, layer: str) -> np.ndarray:
    image = Image.open(io.BytesIO(png))
    if layer == "image":
        return np.asarray(image.convert("RGB"), dtype=np.uint8)
    if layer == "semantic":
        return np.asarray(image, dtype=np.uint8)
    return np.asarray(image).astype(np.uint16)


def map_bundle(
    height: int,
    width: int,
    frames: Sequence[str],
    semantic_pngs: Sequence[bytes],
    instance_pngs: Sequence[bytes],
    tasks: Sequence[str] | None = None,
) -> bytes:
    """A MAP_BUNDLE of already-encoded maps (8-bit semantic, 16-bit instance PNGs)."""
    return Bundle(
        ["semantic", "instance"],
        height,
        width,
        list(frames),
        [[s, i] for s, i in zip(semantic_pngs, instance_pngs)],
        list(tasks or []),
    ).to_bytes()
