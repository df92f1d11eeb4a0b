"""--style IMAGE, --reference VIEW=IMAGE, --style-weights TEXT,JOINT and --style-below T: the
reference images that guide coarse, edit and refine beside the prompt (docs/style.md)."""

import click

from m3d.cli.options import config_options

WEIGHTS = ("style_weights", "style_below")
"""The config fields that weigh the images (m3d.stages.config.StyleGuidance)."""


def _views(ctx, param, values: tuple[str, ...]) -> dict[str, str]:
    """VIEW=IMAGE values as a dict (the views' names are the stage's to check)."""
    named: dict[str, str] = {}
    for value in values:
        view, equals, path = value.partition("=")
        if not equals or not view or not path:
            raise click.BadParameter(f"{value!r}: give VIEW=IMAGE, e.g. front=mug-front.png")
        if view in named:
            raise click.BadParameter(f"{view} is given twice; give one image a view")
        named[view] = path
    return named


def guidance_options(cls: type):
    """The image-guidance options of a stage whose config is `cls`."""

    def decorate(f):
        f = config_options(cls, WEIGHTS, {"style_weights": "TEXT,JOINT", "style_below": "T"})(f)
        f = click.option(
            "--reference",
            "reference_paths",
            multiple=True,
            callback=_views,
            metavar="VIEW=IMAGE",
            help="A content reference: each view is scored with the image of the labelled "
            "direction nearest to it (front, side, back, overhead; repeat for each).",
        )(f)
        return click.option(
            "--style",
            "style_path",
            default=None,
            metavar="IMAGE",
            help="A style image that guides every view beside the prompt (the paper's extended "
            "guidance; needs a prior that reads images).",
        )(f)

    return decorate
