"""`m3d eval`: score a mesh against the ground truth of a builtin-world caption."""

import json
import math

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import STDIO, echo_data, input_argument, read_checkpoint
from m3d.cli.options import seed_option


@click.command(
    "eval",
    context_settings=CONTEXT_SETTINGS,
    short_help="Score a mesh against the builtin world.",
)
@input_argument
@click.option("--prompt", default=None, help="The builtin-world caption it was made from.")
@click.option(
    "--against",
    "against_path",
    default=None,
    metavar="PATH",
    help="Also the voxel IoU with this mesh file or checkpoint, in the same frame (iou_against).",
)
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
    input_path: str | None,
    prompt: str | None,
    against_path: str | None,
    resolution: int,
    samples: int,
    seed: int,
) -> None:
    """Compare INPUT with the ground truth of a builtin-world caption, or with another mesh;
    print JSON scores.

    INPUT is a field checkpoint (its surface at the extract stage's automatic density
    threshold, coloured by its albedo field), a dmtet checkpoint (its marching-tetrahedra mesh,
    coloured by its volume texture) or the path of a mesh file (.glb, .gltf, .obj, .ply, .off,
    .stl) in m3d's world frame (glTF's +Y up is converted back); '-' or nothing reads a
    checkpoint from stdin. Keys: iou (voxel IoU; best over turns about the up axis for objects
    without a front), chamfer (world units), color_error (mean CIEDE2000 of the albedo; null for
    a mesh without colours), pattern_score (balanced accuracy of pattern against base colour;
    patterned captions only), front_score (feature on the right side and not mirrored; objects
    with a front only); a score that cannot be computed is null. With --against OTHER (a
    mesh file or checkpoint, read as INPUT is), also iou_against: the voxel IoU of the two
    surfaces in one frame, with no turns (how much of its input an edit kept); --prompt may
    then be left out, and the caption's keys are then absent. See docs/world.md.

    \b
    Examples:
      m3d eval cube.field.m3d --prompt "a red cube"
      m3d eval cube.mesh.m3d --prompt "a red cube with white stripes" | jq .pattern_score
      m3d eval cube.glb --prompt "a red cube"
      m3d coarse "a red cube" | m3d eval --prompt "a red cube"
      m3d eval mug.ply --prompt "a mug with a red handle" | jq .front_score
      m3d eval blue.glb --against red.glb | jq .iou_against
    """
    from dataclasses import asdict

    from m3d.errors import InputError
    from m3d.stages.field_mesh import file_surface, scored_surface
    from m3d.world.captions import parse
    from m3d.world.evaluate import evaluate, mesh_iou

    if prompt is None and against_path is None:
        raise InputError("give --prompt CAPTION (the ground truth), --against PATH, or both")
    if against_path == "-":
        raise InputError("--against: give the path of a mesh file or checkpoint, not stdin")
    description = None if prompt is None else parse(prompt)
    if input_path in STDIO:  # a checkpoint; a mesh file needs a path (its extension names it)
        input_path = "<stdin>"
        mesh = scored_surface(read_checkpoint(None), input_path)
    else:
        mesh = file_surface(input_path)
    scores = {}
    if description is not None:
        graded = evaluate(mesh, description, resolution=resolution, samples=samples, seed=seed)
        scores = asdict(graded)
    if against_path is not None:
        scores["iou_against"] = mesh_iou(mesh, file_surface(against_path), resolution)
    finite = {  # NaN and infinity are not JSON: a score that could not be computed is null
        k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in scores.items()
    }
    report = {
        "input": input_path,
        "prompt": prompt,
        **({"against": against_path} if against_path is not None else {}),
        "resolution": resolution,
        "samples": samples,
        **finite,
    }
    echo_data(json.dumps(report, indent=2, sort_keys=True, allow_nan=False))
