"""The one writer of generated files: one jinja Environment over ``templates/``, one table of
what a controller folder holds for each backend and each kind of target.

Every file apc renders comes through :func:`render_file`: the controller folder
(:func:`render_folder`, from :data:`TEMPLATES`), the helper program that runs DAQP's setup at
code generation (``daqp_render.c``) and the peers' bench program (``bench_peers.c``). The
context is a :class:`~apc_codegen.emit.context.Context` (a plain dict for the helpers); its
digest goes into ``codegen.json`` (:func:`write_codegen_info`), so two folders rendered from
the same context are told apart from two that only share a design. design.json is the
artifact's own writer's (:func:`apc_codegen.design.artifact.save_artifact_body`).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from pathlib import Path

import jinja2

from apc_codegen.emit.options import instances_per_process

__all__ = ["TEMPLATES", "folder_files", "output_name", "render_file", "render_folder",
           "template_dir", "write_codegen_info", "write_target_info"]

BOTH, DAQP, OSQP = ("osqp", "daqp"), ("daqp",), ("osqp",)
HOST, MCU, ANY = ("host",), ("mcu",), ("host", "mcu")
#: Every template of a controller folder, by who uses it: (the backends, the kinds of target)
#: -> templates; ``{backend}`` is the solver's. An MCU folder also builds for the host (the
#: bit-identity check), from its own Makefile.
TEMPLATES = {
    (BOTH, ANY): ("apc_controller.h.j2", "apc_workspace.h.j2", "apc_hooks.h.j2", "apc.h.j2",
                  "apc_controller.c.j2", "apc_backend.h.j2", "apc_data.h.j2", "apc_data.c.j2",
                  "backend_{backend}.c.j2"),
    (DAQP, ANY): ("daqp_workspace.h.j2",),
    (OSQP, HOST): ("apc_polish.h.j2", "apc_polish.c.j2"),
    (BOTH, HOST): ("bench_main.c.j2", "Makefile.j2", "README.md.j2"),
    (DAQP, MCU): tuple(f"target/{name}.j2" for name in (
        "daqp_unused.c", "startup.c", "link.ld", "harness.h", "host_io.c", "harness_main.c",
        "minimal_main.c", "Makefile", "README.md")),
}
#: A file is named as its template without ``target/`` and ``.j2``, but for these.
OUTPUT_NAMES = {"backend_{backend}.c.j2": "apc_backend.c",
                "daqp_workspace.h.j2": "apc_daqp_workspace.h"}


def output_name(template: str) -> str:
    """The name in the controller folder of the file rendered from ``template``."""
    return OUTPUT_NAMES.get(template, template.removeprefix("target/").removesuffix(".j2"))


def template_dir() -> Path:
    """``templates/`` of the source tree, or the copy installed as package data."""
    package = Path(__file__).resolve().parents[1]
    for cand in (package.parent / "templates", package / "templates"):
        if cand.is_dir():
            return cand
    raise FileNotFoundError("templates/ not found next to apc_codegen")


@functools.lru_cache(maxsize=1)
def _environment() -> jinja2.Environment:
    """The one Environment: a missing key is an error, blocks leave no blank lines."""
    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(template_dir())),
                              undefined=jinja2.StrictUndefined, trim_blocks=True,
                              lstrip_blocks=True, keep_trailing_newline=True)


def render_file(template: str, path: Path, context) -> Path:
    """Render ``template`` with ``context`` into ``path`` (the template's name is passed on
    as ``template``, for the do-not-edit line)."""
    values = context if isinstance(context, Mapping) else context.values
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_environment().get_template(template).render(template=template, **values))
    return path


def folder_files(backend: str, kind: str) -> list[tuple[str, str]]:
    """(template, output) of every :data:`TEMPLATES` entry for ``backend`` on a ``kind``
    target."""
    return [(template.format(backend=backend), output_name(template))
            for (backends, kinds), templates in TEMPLATES.items()
            if backend in backends and kind in kinds for template in templates]


def render_folder(context, out: Path) -> list[Path]:
    """Every file of the controller folder the context's backend and target kind use."""
    v = context.values
    return [render_file(template, out / output, context)
            for template, output in folder_files(v["backend"], v["target_kind"])]


def write_codegen_info(context, out: Path) -> Path:
    """codegen.json: what a program or the binding reads about this folder's C, and the
    digest of the context it was rendered from."""
    v = context.values
    info = {"design": v["name"], "hash": v["hash"], "prefix": v["prefix"],
            "backend": v["backend"], "float_type": v["float_type"], "target": v["target"],
            "instances_per_process": instances_per_process(v["backend"]),
            "context_sha256": context.digest()}
    if "blocks" in v:   # DAQP: the QP blocks' sizes (apc bench counts a step's work)
        info["ldp_blocks"] = [{"qp": b["qp_name"], "n": b["n"], "m": b["m"], "nt": b["nt"]}
                              for b in v["blocks"]]
    path = out / "codegen.json"
    path.write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    return path


def write_target_info(context, out: Path) -> Path:
    """target.json of an MCU folder: its clock, budget, caps and QEMU machine (apc bench)."""
    v = context.values
    path = out / "target.json"
    path.write_text(json.dumps(
        {"target": v["target"], "float_type": v["float_type"], "clock_mhz": v["clock_mhz"],
         "budget_us": v["budget_us"], "iteration_caps": list(v["caps"]),
         "blocks": {b["key"]: [b["n"], b["m"]] for b in v["blocks"]},
         "qemu_machine": v["qemu_machine"], "icount_shift": v["icount_shift"],
         "ticks_per_instruction": v["ticks_per_instruction"]}, indent=1) + "\n")
    return path
