"""`m3d eval`: score a mesh against the ground truth of a builtin-world caption."""

import json
import math

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import STDIO, input_argument, read_checkpoint
from m3d.cli.options import seed_option


@click.command(
    "eval",
    context_settings=CONTEXT_SETTINGS,
    short_help="Score a mesh against the builtin world.",
)
@input_argument
@click.option("--prompt", required=True, help="The builtin-world caption it was made from.")
@click.option(
    "--resolution",
    type=click.IntRange(16, 256),
    default=64,
    show_default=True,
    help="Voxels per side for IoU.",
)
@click.option(
    "--samples",
    type=click.IntRange(100, 1_000_000),
    default=20000,
    show_default=True,
    help="Surface samples for Chamfer, colour and pattern scores.",
)
@seed_option(help="Seed of the surface samples.")
@verbosity_options
def eval_command(
    input_path: str | None, prompt: str, resolution: int, samples: int, seed: int
) -> None:
    """Compare INPUT with the ground truth of a builtin-world caption; print JSON scores.

    INPUT is a field checkpoint (its surface at the extract stage's automatic density
    threshold, coloured by its albedo field), a dmtet checkpoint (its marching-tetrahedra mesh,
    coloured by its volume texture) or the path of a mesh file (.glb, .gltf, .obj, .ply, .off,
    .stl) in m3d's world frame (glTF's +Y up is converted back); '-' or nothing reads a
    checkpoint from stdin. Keys: iou (voxel IoU; best over turns about the up axis for objects
    without a front), chamfer (world units), color_error (mean CIEDE2000 of the albedo; null for
    a mesh without colours), pattern_score (balanced accuracy of pattern against base colour;
    patterned captions only), front_score (feature on the right side and not mirrored; objects
    with a front only); a score that cannot be computed is null. See docs/world.md.

    \b
    Examples:
      m3d eval cube.field.m3d --prompt "a red cube"
      m3d eval cube.mesh.m3d --prompt "a red cube with white stripes" | jq .pattern_score
      m3d eval cube.glb --prompt "a red cube"
      m3d coarse "a red cube" | m3d eval --prompt "a red cube"
      m3d eval mug.ply --prompt "a mug with a red handle" | jq .front_score
    """
    from dataclasses import asdict

    from m3d.stages.field_mesh import file_surface, scored_surface
    from m3d.world.captions import parse
    from m3d.world.evaluate import evaluate

    description = parse(prompt)
    if input_path in STDIO:  # a checkpoint; a mesh file needs a path (its extension names it)
        input_path = "<stdin>"
        mesh = scored_surface(read_checkpoint(None), input_path)
    else:
        mesh = file_surface(input_path)
    scores = evaluate(mesh, description, resolution=resolution, samples=samples, seed=seed)
    finite = {  # NaN and infinity are not JSON: a score that could not be computed is null
        k: None if isinstance(v, float) and not math.isfinite(v) else v
        for k, v in asdict(scores).items()
    }
    report = {
        "input": input_path,
        "prompt": prompt,
        "resolution": resolution,
        "samples": samples,
        **finite,
    }
    click.echo(json.dumps(report, indent=2, sort_keys=True, allow_nan=False))
