"""Shared fixtures: each reference design is built once per test session."""

import socket
from pathlib import Path

import pytest

from apc_codegen.design.config import load_design_file
from apc_codegen.pipeline import certify

ROOT = Path(__file__).resolve().parents[1]
DESIGNS = ROOT / "designs"


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port on ``host`` that was free a moment ago (bound, read and released)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind((host, 0))
    port = probe.getsockname()[1]
    probe.close()
    return port


@pytest.fixture(scope="session")
def paper_spec():
    return load_design_file(DESIGNS / "paper_example.toml")


@pytest.fixture(scope="session")
def drone_spec():
    return load_design_file(DESIGNS / "drone.toml")


@pytest.fixture(scope="session")
def paper_design(paper_spec):
    return certify(paper_spec)


@pytest.fixture(scope="session")
def drone_design(drone_spec):
    return certify(drone_spec)


@pytest.fixture(scope="session")
def drone_daqp(drone_design, tmp_path_factory):
    """The drone's generated C controller (DAQP backend), generated and built once per session
    for every module that flies it (the bridge, PX4 SITL)."""
    from apc_codegen.emit import generate
    from apc_codegen.emit.binding import build
    out = tmp_path_factory.mktemp("drone-daqp") / "drone"
    generate(drone_design.artifact(), out, backend="daqp")
    build(out)
    return out
