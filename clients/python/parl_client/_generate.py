"""Generates the gRPC stubs of `proto/parl/v1/*.proto` into `parl_client/_proto/`.

Run by `setup.py` at build time, or by hand (`python parl_client/_generate.py`)
in a checkout. protoc writes imports by proto path (`from parl.v1 import
artifact_pb2`); they are rewritten to `parl_client._proto.parl.v1` so the
stubs live inside this package instead of claiming a top-level `parl`.
"""

import os
import re
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
# The repository's contract, two levels above clients/python/.
DEFAULT_PROTO_ROOT = PACKAGE.parent.parent.parent / "proto"
OUT = PACKAGE / "_proto"
IMPORT = re.compile(r"^from parl\.v1 import ", re.MULTILINE)


def proto_root() -> Path:
    root = Path(os.environ.get("PARL_PROTO_DIR", DEFAULT_PROTO_ROOT))
    if not (root / "parl" / "v1").is_dir():
        raise SystemExit(
            f"parl_client: no parl/v1/*.proto under {root}; build from a PARL checkout "
            "or set PARL_PROTO_DIR to its proto/ folder"
        )
    return root


def generate() -> None:
    import grpc_tools
    from grpc_tools import protoc

    root = proto_root()
    protos = sorted(str(p.relative_to(root)) for p in (root / "parl" / "v1").glob("*.proto"))
    target = OUT / "parl" / "v1"
    target.mkdir(parents=True, exist_ok=True)
    for folder in (OUT, OUT / "parl", target):
        (folder / "__init__.py").touch()
    well_known = Path(grpc_tools.__file__).parent / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{root}",
        f"-I{well_known}",
        f"--python_out={OUT}",
        f"--pyi_out={OUT}",
        f"--grpc_python_out={OUT}",
        *protos,
    ]
    if protoc.main(args) != 0:
        raise SystemExit(f"parl_client: protoc failed on {', '.join(protos)} under {root}")
    for stub in target.glob("*.py*"):
        text = stub.read_text()
        stub.write_text(IMPORT.sub("from parl_client._proto.parl.v1 import ", text))


if __name__ == "__main__":
    generate()
    sys.exit(0)
