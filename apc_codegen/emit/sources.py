"""DAQP's C sources: fetched once from its source distribution, then read offline.

``python -m apc_codegen.emit.fetch_daqp`` (``make setup`` runs it) downloads DAQP's sdist from the
package registry into the cache (``$APC_CACHE``, else ``~/.cache/apc``) and unpacks its ``csrc/``.
Code generation only reads that cache: :func:`daqp_sources` never reaches the network, and where
the cache has no sources its error names the one command that fetches them. ``--no-binary daqp``
(not ``:all:``) asks for DAQP's own sdist only; the build tools pip may need to read its
metadata come as wheels, so nothing else is compiled.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from apc_codegen.errors import ToolchainError

__all__ = ["DAQP_VERSION", "FETCH_COMMAND", "cache_dir", "daqp_sources", "fetch_daqp_sources"]

#: The DAQP release whose C sources the generated code compiles (pinned in pyproject.toml too).
DAQP_VERSION = "0.11.0"
#: The command that fills the cache (what an error about missing sources tells to run).
FETCH_COMMAND = "python -m apc_codegen.emit.fetch_daqp"


def cache_dir() -> Path:
    return Path(os.environ.get("APC_CACHE", Path.home() / ".cache" / "apc"))


def _csrc() -> Path:
    return cache_dir() / f"daqp-{DAQP_VERSION}" / "csrc"


def daqp_sources() -> Path:
    """DAQP's ``csrc/`` in the cache (offline); a :class:`ToolchainError` if it is not there."""
    csrc = _csrc()
    if not (csrc / "src").is_dir() or not (csrc / "include").is_dir():
        raise ToolchainError(f"{csrc.parent}: DAQP {DAQP_VERSION}'s C sources are not there "
                             f"(fetch them once: `{FETCH_COMMAND}`, as make setup does)")
    return csrc


def fetch_daqp_sources() -> Path:
    """Download DAQP's sdist into the cache unless its sources are there; returns ``csrc/``."""
    csrc = _csrc()
    if (csrc / "src").is_dir() and (csrc / "include").is_dir():
        return csrc
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--no-binary",
               "daqp", f"daqp=={DAQP_VERSION}", "-d", tmp]
        res = subprocess.run(cmd, capture_output=True, text=True)
        archives = list(Path(tmp).glob("daqp-*.tar.gz"))
        if res.returncode != 0 or not archives:
            raise ToolchainError(f"could not fetch DAQP {DAQP_VERSION}'s sources from the "
                                 f"package registry: {res.stderr.strip()[-300:]}")
        with tarfile.open(archives[0]) as tar:
            members = [m for m in tar.getmembers() if "/csrc/" in m.name]
            tar.extractall(cache_dir(), members=members, filter="data")
    return daqp_sources()

