"""`m3d export`: a field or dmtet checkpoint to a textured mesh file (.glb, .gltf, .obj, .ply,
.usda, .usdc, .usdz)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import file_output_options, input_argument
from m3d.cli.options import config_options, preset_option
from m3d.stages.config import ExportConfig

OPTIONS = ("texture_size", "faces", "max_error", "texture", "vertex_colors", "texture_format")
OPTIONS += ("resolution", "origin", "embed")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Write a textured mesh file.")
@input_argument
@file_output_options(
    "The mesh file; its extension picks the format (.glb, .gltf, .obj, .ply, .usda, .usdc, .usdz).",
    overwrite="Replace the output files if they exist.",
)
@config_options(ExportConfig, OPTIONS, metavars={"faces": "auto|N"})
@click.option(
    "--name",
    default=None,
    help="Name of the node, mesh and material in the file [default: the prompt, as a-red-cube].",
)
@preset_option
@verbosity_options
def export(input_path, output_path, preset, overwrite, name, **values) -> None:
    """Write the mesh of INPUT (stdin by default) as a file that opens in other software.

    INPUT is a dmtet checkpoint (`m3d refine`, `m3d extract`) or a field checkpoint (`m3d
    coarse`, whose density surface is extracted on a --resolution grid). The surface is
    cleaned (duplicates, specks, non-manifold edges, orientation), decimated to the fewest
    faces within --max-error of its shape (or to --faces N), unwrapped into UV charts and its
    colour field baked into a base-colour texture, with the space between charts filled so no
    background bleeds in. The object stands on the ground at the origin (--origin bottom), in
    metres (one world unit is a metre). .glb and .gltf (with OUT.bin and OUT_gltf_albedo.png
    beside it) are +Y up with a PBR material, as are .obj (with OUT.mtl and OUT_obj_albedo.png)
    and USD (.usdz, one package; .usda and .usdc with OUT_usda_albedo.png, OUT_usdc_albedo.png;
    needs pip install 'm3d[usd]'); .ply is +Z up with vertex colours. Node, mesh and material
    are named after the prompt (--name).

    \b
    Examples:
      m3d coarse "a red cube" | m3d refine | m3d export -o cube.glb
      m3d export cube.mesh.m3d -o cube.obj --texture-size 2048 --faces 20000
      m3d export cube.field.m3d -o cube.ply --resolution 192
      m3d export cube.mesh.m3d -o cube.gltf --embed --name hero-cube --overwrite
      m3d export cube.mesh.m3d -o cube.usdz
    """
    import time

    from m3d.cli.common import resolve_device
    from m3d.cli.io import Output, read_checkpoint
    from m3d.cli.progress import command_progress
    from m3d.errors import InputError
    from m3d.formats.atomic import atomic_write_set
    from m3d.formats.mesh_export import exporter_for
    from m3d.stages import export as stage
    from m3d.stages.request import Given, new_config

    exporter_for(output_path)  # an unknown format fails before anything else
    stage.check_name(name)
    cfg = new_config("export", Given(preset=preset, options=values, device=resolve_device().type))
    target = Output.prepare(output_path, binary=True, overwrite=overwrite).path
    if target is None:
        raise InputError(f"{output_path}: is stdout; export writes files: give a file path")
    output_path = str(target)  # a link is written through, as if its target were given
    exporter_for(output_path)
    began = time.monotonic()
    outputs = {
        name: Output.prepare(str(target.with_name(name)), binary=True, overwrite=overwrite)
        for name in stage.file_names(cfg, output_path)
    }
    checkpoint = read_checkpoint(input_path, ("field", "dmtet"), needed_by="export")
    with command_progress("export") as shown:

        def progress(event) -> None:
            step = stage.STEPS[event.step - 1]
            shown.note(f"export: {step} done ({time.monotonic() - began:.1f} s)")

        source = input_path or "<stdin>"
        files, mesh = stage.run(
            checkpoint, cfg, target=output_path, progress=progress, source=source, name=name
        )
        order = list(files)[1:] + list(files)[:1]  # the main file last: once it exists, all do
        atomic_write_set({outputs[f].path: files[f] for f in order}, overwrite=overwrite)
        shown.note(f"export: wrote {', '.join(files)} ({stage.summary(mesh)})")
