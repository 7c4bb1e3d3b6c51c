"""Builds `parl_client` with its gRPC stubs generated from the repository's
`proto/` by grpcio-tools (see `parl_client/_generate.py`)."""

import importlib.util
from pathlib import Path

from setuptools import setup

HERE = Path(__file__).resolve().parent


def _generator():
    spec = importlib.util.spec_from_file_location(
        "parl_client_generate", HERE / "parl_client" / "_generate.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# Generated before `setup()` is told the packages: every command (the
# `egg_info` pip runs first, `build_py`, editable installs) checks that
# `parl_client/_proto` exists, and on a fresh clone it does not yet.
_generator().generate()

setup(
    packages=[
        "parl_client",
        "parl_client._proto",
        "parl_client._proto.parl",
        "parl_client._proto.parl.v1",
    ],
)
