"""Code generation: a design artifact -> the C controller, for the host or an MCU target
(:func:`generate`; the stages are in :mod:`apc_codegen.emit.codegen`)."""

from __future__ import annotations

from apc_codegen.emit.codegen import generate

__all__ = ["generate"]
