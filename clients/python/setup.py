"""Builds `parl_client` with its gRPC stubs generated from the repository's
`proto/` by grpcio-tools (see `parl_client/_generate.py`)."""

import importlib.util
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


def _generator():
    spec = importlib.util.spec_from_file_location(
        "parl_client_generate", HERE / "parl_client" / "_generate.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BuildPyWithStubs(build_py):
    """Generates `parl_client/_proto/` before the package is copied."""

    def run(self):
        _generator().generate()
        super().run()


setup(
    packages=[
        "parl_client",
        "parl_client._proto",
        "parl_client._proto.parl",
        "parl_client._proto.parl.v1",
    ],
    cmdclass={"build_py": BuildPyWithStubs},
)
