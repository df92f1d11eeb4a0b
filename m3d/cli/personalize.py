"""`m3d personalize IMAGES... --token T --class-word W -o S.prior`: DreamBooth on a subject."""

from dataclasses import fields

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import output_options
from m3d.cli.options import config_options, preset_option, seed_option
from m3d.cli.runs import run_options
from m3d.stages.config import PersonalizeConfig

PRIOR = (
    "builtin (default: both builtin priors), builtin:pixel, builtin:latent, or diffusers:PATH "
    "(Stable Diffusion: LoRA adapters)."
)


@click.command(
    context_settings=CONTEXT_SETTINGS, short_help="Teach the priors a subject (DreamBooth)."
)
@click.argument("image_paths", metavar="IMAGES...", nargs=-1)
@click.option("--token", default=None, metavar="WORD", help="The identifier, e.g. '[V]'.")
@click.option(
    "--class-word", default=None, metavar="WORD", help="What kind of thing it is, e.g. mug."
)
@click.option("--prior", "prior_value", default=None, metavar="PRIOR", help=PRIOR)
@preset_option
@config_options(PersonalizeConfig, [f.name for f in fields(PersonalizeConfig)])
@seed_option(default=None, help="Random seed [default: 0].")
@run_options(None, "FILE", "prior file", "Continue the run saved in FILE.")
@output_options
@verbosity_options
def personalize(image_paths, token, class_word, **params) -> None:
    """Fine-tune the priors on IMAGES of one subject so that TOKEN stands for it (DreamBooth, as
    Magic3D personalizes text-to-3D), and write one prior file for every stage.

    IMAGES are 4 to 6 pictures of the subject (PNG, JPEG, TIFF or EXR): cut-outs with an alpha
    channel are framed so that the subject spans --subject-span of the frame and put over
    random backgrounds, a subject on a plain background is used as it is; each is
    centre-cropped to a square. The priors learn them under "a TOKEN WORD" and keep
    what "a WORD" meant with images they sample of it first (prior preservation, cached). With
    the builtin priors (the default) both are personalized, and the file serves `m3d coarse`,
    `m3d edit` and `m3d refine` alike (--prior FILE); with diffusers:PATH, LoRA adapters of
    its U-Net and the identifier's embedding are written, with a reference to the pipeline
    (docs/personalize.md). A resumed run personalizes the priors it recorded.

    \b
    Examples:
      m3d personalize photos/*.png --token "[V]" --class-word mug -o my-mug.prior
      m3d coarse "a [V] mug" --prior my-mug.prior | m3d refine --prior my-mug.prior \\
          | m3d export -o my-mug.glb
      m3d prior info --prior my-mug.prior
      m3d personalize photos/*.png --token sks --class-word dog --prior diffusers:sd15 -o d.prior
      m3d personalize photos/*.png --token "[V]" --class-word mug -o m.prior --save-every 100
      m3d personalize photos/*.png --token "[V]" --class-word mug --resume m.prior -o m.prior \\
          --overwrite
    """
    from m3d.cli.progress import Phases
    from m3d.cli.runs import Run
    from m3d.stages import personalize as stage

    run = Run.prepare("personalize", params, saved="prior file")
    request = stage.resolve(run.given(params), image_paths, token, class_word)
    with Phases("personalize") as phases:
        result = stage.run(request, progress_for=phases.reporter, saving=run.saving())
    run.write(result)
