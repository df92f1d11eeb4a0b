"""`m3d eval`: score a mesh against the ground truth of a builtin-world caption."""

import json

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import STDIO, echo_data, input_argument, read_checkpoint
from m3d.cli.options import config_options, seed_option
from m3d.stages.config import EvalConfig


@click.command(
    "eval", context_settings=CONTEXT_SETTINGS, short_help="Score a mesh against the builtin world."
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
@config_options(EvalConfig, ("resolution", "samples"))
@seed_option(help="Seed of the surface samples.")
@verbosity_options
def eval_command(input_path, prompt, against_path, seed, **options) -> None:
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
    with a front only), roughness (outer area over the ground truth's at the same volume: 1 for
    the true shape at any size, above for a rough surface or floaters, below for one rounder
    than the truth); a score that cannot be computed is null. With --against OTHER (a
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
    from m3d.stages import scores
    from m3d.stages.config import override

    scores.check_request(prompt, against_path)
    if input_path in STDIO:  # a checkpoint; a mesh file needs a path (its extension names it)
        input_path = "<stdin>"
        mesh = scores.scored_surface(read_checkpoint(None), input_path)
    else:
        mesh = scores.file_surface(input_path)
    cfg = override(EvalConfig(), options)
    report = scores.report(mesh, input_path, prompt, against_path, cfg, seed)
    echo_data(json.dumps(report, indent=2, sort_keys=True, allow_nan=False))
