"""`m3d export`: a field or dmtet checkpoint to a textured mesh file (.glb, .gltf, .obj, .ply)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import file_output_options, input_argument


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Write a textured mesh file.")
@input_argument
@file_output_options(
    "The mesh file; its extension picks the format (.glb, .gltf, .obj, .ply).",
    overwrite="Replace the output files if they exist.",
)
@click.option(
    "--texture-size",
    type=click.IntRange(16, 8192),
    default=1024,
    show_default=True,
    help="Side of the baked texture (texels).",
)
@click.option(
    "--faces",
    type=click.IntRange(0),
    default=50000,
    show_default=True,
    help="Decimate to about this many faces (0: keep all).",
)
@click.option("--no-texture", is_flag=True, help="Geometry only: no texture, no colours.")
@click.option("--vertex-colors", is_flag=True, help="Colour per vertex instead of a texture.")
@click.option(
    "--texture-format",
    type=click.Choice(["png", "exr"]),
    default="png",
    show_default=True,
    help="Texture file type (exr: linear half floats, .obj only).",
)
@click.option(
    "--resolution",
    type=click.IntRange(16, 512),
    default=128,
    show_default=True,
    help="Grid cells per side for a field checkpoint's surface.",
)
@verbosity_options
def export(
    input_path,
    output_path,
    texture_size,
    faces,
    no_texture,
    vertex_colors,
    texture_format,
    resolution,
    overwrite,
) -> None:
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

    from m3d.cli.io import Output, read_checkpoint
    from m3d.errors import InputError
    from m3d.formats.mesh_export import exporter_for

    exporter = exporter_for(output_path)
    target = Path(output_path)
    if no_texture and vertex_colors:
        raise InputError("--no-texture and --vertex-colors: choose one")
    suffix = target.suffix.lower()
    if texture_format == "exr" and suffix != ".obj":
        raise InputError(f"--texture-format exr: {suffix} files take PNG textures; use .obj")
    if suffix == ".ply" and not no_texture:
        vertex_colors = True  # PLY has no texture maps
    outputs = {target.name: Output.prepare(output_path, binary=True, overwrite=overwrite)}
    for name in _side_files(target, no_texture or vertex_colors, texture_format):
        outputs[name] = Output.prepare(
            str(target.with_name(name)), binary=True, overwrite=overwrite
        )
    checkpoint = read_checkpoint(input_path, ("field", "dmtet"), needed_by="export")
    from m3d.stages.export import STEPS, ExportConfig
    from m3d.stages.export import export as stage

    cfg = ExportConfig(
        texture_size=texture_size,
        faces=faces or None,
        texture=not no_texture,
        vertex_colors=vertex_colors,
        resolution=resolution,
        texture_format=texture_format,
    )
    began = time.monotonic()

    def progress(event) -> None:
        _status(f"export: {STEPS[event.step - 1]} done ({time.monotonic() - began:.1f} s)")

    mesh = stage(checkpoint, input_path or "<stdin>", cfg, progress)
    files = exporter(mesh, target.stem)
    for name in list(files)[1:] + list(files)[:1]:  # the main file last: once it exists, all do
        outputs[name].write(files[name])
    _status(f"export: wrote {', '.join(files)} ({len(mesh.faces)} faces, {len(mesh.vertices)} "
            f"vertices{_texture_note(mesh)})")  # fmt: skip


def _side_files(target, colours_only: bool, texture_format: str) -> list[str]:
    """The files an OBJ export writes beside OUT.obj."""
    if target.suffix.lower() != ".obj" or colours_only:
        return []
    return [f"{target.stem}.mtl", f"{target.stem}.{texture_format}"]


def _texture_note(mesh) -> str:
    if mesh.texture is None:
        return ""
    return f", {mesh.texture.shape[1]}x{mesh.texture.shape[0]} texture"


def _status(line: str) -> None:
    from m3d.cli.common import verbosity

    if verbosity() >= 0:
        click.echo(line, err=True)
