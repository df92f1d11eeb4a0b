"""`m3d prior`: look at a prior: `info` describes it, `sample` shows what it believes."""

import json

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import echo_data
from m3d.cli.prior_onnx import export_onnx
from m3d.cli.prior_option import prior_option
from m3d.cli.prior_sample import sample


@click.group(context_settings=CONTEXT_SETTINGS, short_help="Describe or sample a prior.")
def prior() -> None:
    """Describe a prior or sample images from it.

    PRIOR is builtin:pixel (the coarse stage's default, 32²), builtin:latent (the refine
    stage's, 128²), a prior file written by the training (`python -m training`), onnx:DIR, a folder
    written by `m3d prior export-onnx` (the denoiser runs in ONNX Runtime), or diffusers:PATH, a
    local Stable Diffusion or DeepFloyd IF pipeline folder.

    \b
    Examples:
      m3d prior info
      m3d prior sample "a red cube, front view" -o cube.png
      m3d prior sample "a red cube with white stripes, side view" --prior builtin:latent -o s.png
      m3d prior export-onnx -o pixel-onnx && m3d coarse "a red cube" --prior onnx:pixel-onnx
    """


@prior.command(context_settings=CONTEXT_SETTINGS, short_help="Describe a prior file as JSON.")
@prior_option
@verbosity_options
def info(prior_path: str | None) -> None:
    """Print a prior's kind, space, resolution, size and vocabulary as JSON.

    \b
    Examples:
      m3d prior info | jq .resolution
      m3d prior info --prior builtin:latent
    """
    from m3d.priors.load import describe, load_prior, parse_prior

    if prior_path and parse_prior(prior_path, "pixel").backend == "file":
        from m3d.formats.checkpoint import read_checkpoint_file
        from m3d.priors.personal import describe_personal, is_personal

        held = read_checkpoint_file(prior_path, ("prior",), needed_by="--prior")
        if is_personal(held):  # each part described (a LoRA part from its record alone)
            report = describe_personal(held, prior_path, lambda p: describe(p, None, prior_path))
            echo_data(json.dumps(report, indent=2, sort_keys=True))
            return
    prior_model, checkpoint = load_prior(prior_path, "pixel")
    report = describe(prior_model, checkpoint, parse_prior(prior_path, "pixel").describe())
    echo_data(json.dumps(report, indent=2, sort_keys=True))


prior.add_command(sample)
prior.add_command(export_onnx)
