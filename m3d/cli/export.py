"""`m3d export`: a field or dmtet checkpoint to a textured mesh file (.glb, .gltf, .obj, .ply)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import file_output_options, input_argument
from m3d.cli.options import config_options, given, preset_option
from m3d.stages.config import ExportConfig

OPTIONS = ("texture_size", "faces", "texture", "vertex_colors", "texture_format", "resolution")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Write a textured mesh file.")
@input_argument
@file_output_options(
    "The mesh file; its extension picks the format (.glb, .gltf, .obj, .ply).",
    overwrite="Replace the output files if they exist.",
)
@config_options(ExportConfig, OPTIONS)
@preset_option
@verbosity_options
def export(input_path, output_path, preset, overwrite, **values) -> None:
    """Write the mesh of INPUT (stdin by default) as a file that opens in other software.

    INPUT is a dmtet checkpoint (`m3d refine`, `m3d extract`) or a field checkpoint (`m3d
    coarse`, whose density surface is extracted on a --resolution grid). The surface is
    cleaned (duplicates, specks, non-manifold edges, orientation), decimated to --faces,
    unwrapped into UV charts and its colour field baked into a base-colour texture, with the
    space between charts filled so no background bleeds in. glTF files are +Y up in metres
    (one world unit is a metre) with a PBR material; .obj comes with OUT.mtl and OUT.png beside
    it; .ply carries vertex colours.

    \b
    Examples:
      m3d coarse "a red cube" | m3d refine | m3d export -o cube.glb
      m3d export cube.mesh.m3d -o cube.obj --texture-size 2048 --faces 20000
      m3d export cube.field.m3d -o cube.ply --resolution 192
      m3d export cube.mesh.m3d -o cube.gltf --vertex-colors --overwrite
    """
    import time
    from pathlib import Path

    from m3d.cli.common import resolve_device
    from m3d.cli.io import Output, read_checkpoint
    from m3d.formats.atomic import atomic_write_set
    from m3d.formats.mesh_export import exporter_for
    from m3d.stages import export as stage
    from m3d.stages.config import default_preset, override, preset_config

    exporter_for(output_path)  # an unknown format fails before anything else
    preset = preset or default_preset(resolve_device().type)
    cfg = override(preset_config(preset, "export"), given(values, OPTIONS))
    target = Path(output_path)
    outputs = {
        name: Output.prepare(str(target.with_name(name)), binary=True, overwrite=overwrite)
        for name in stage.file_names(cfg, output_path)
    }
    checkpoint = read_checkpoint(input_path, ("field", "dmtet"), needed_by="export")
    began = time.monotonic()

    def progress(event) -> None:
        _status(f"export: {stage.STEPS[event.step - 1]} done ({time.monotonic() - began:.1f} s)")

    files, mesh = stage.run(
        checkpoint, cfg, target=output_path, progress=progress, source=input_path or "<stdin>"
    )
    order = list(files)[1:] + list(files)[:1]  # the main file last: once it exists, all do
    atomic_write_set({outputs[name].path: files[name] for name in order}, overwrite=overwrite)
    texture = (
        "" if mesh.texture is None else f", {mesh.texture.shape[1]}x{mesh.texture.shape[0]} texture"
    )
    _status(f"export: wrote {', '.join(files)} ({len(mesh.faces)} faces, {len(mesh.vertices)} "
            f"vertices{texture})")  # fmt: skip


def _status(line: str) -> None:
    from m3d.cli.common import verbosity

    if verbosity() >= 0:
        click.echo(line, err=True)
