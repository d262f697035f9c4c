"""``python -m apc_codegen.emit.fetch_daqp``: fetch DAQP's C sources into the cache, once.

``make setup`` runs it; afterwards ``apc codegen`` needs no network (:mod:`.sources`).
"""

from __future__ import annotations

import sys

from apc_codegen.emit.sources import DAQP_VERSION, FETCH_COMMAND, fetch_daqp_sources
from apc_codegen.errors import ToolchainError


def main() -> int:
    try:
        print(f"DAQP {DAQP_VERSION} sources: {fetch_daqp_sources()}")
    except ToolchainError as exc:
        print(f"{FETCH_COMMAND}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())
