"""Code generation: a design artifact -> the C controller, for the host or an MCU target."""

from __future__ import annotations

from pathlib import Path

from apc_codegen.design.artifact import Artifact
from apc_codegen.design.config import check_name
from apc_codegen.emit.codegen import generate_host
from apc_codegen.emit.targets import TARGETS, generate_target
from apc_codegen.errors import UsageError

__all__ = ["generate"]


def generate(art: Artifact, out_dir: str | Path, target: str = "host",
             **override) -> list[Path]:
    """Emit the C controller of ``art`` into ``out_dir``; returns the files written.

    ``target``: ``"host"`` (this machine, the default) or an MCU of
    :data:`apc_codegen.emit.targets.TARGETS` (freestanding, static, for arm-none-eabi-gcc).
    """
    check_name(art.name, "design name")              # before anything is written
    if target == "host":
        return generate_host(art, out_dir, **override)
    if target not in TARGETS:
        raise UsageError(f"--target {target!r}: expected one of {['host', *TARGETS]}")
    return generate_target(art, out_dir, target, **override)
