"""What the optimizing commands (`coarse`, `refine`) share: the --preview, --save-every and
--resume options, their up-front checks, saving as the run goes, and writing the result.
"""

from pathlib import Path

import click

from m3d.cli.io import Output
from m3d.cli.options import count


def run_options(preview_file: str):
    """--preview DIR (writes DIR/`preview_file`), --save-every N and --resume CKPT."""

    def decorate(f):
        f = click.option(
            "--resume",
            "resume_path",
            default=None,
            metavar="CKPT",
            help="Continue the run saved in CKPT (with --iters: up to that many).",
        )(f)
        f = click.option(
            "--save-every",
            type=count(),
            default=None,
            metavar="N",
            help="Write a resumable checkpoint to OUTPUT every N iterations and on Ctrl-C.",
        )(f)
        return click.option(
            "--preview",
            "preview_dir",
            default=None,
            metavar="DIR",
            help=f"Also write a turntable of the result as DIR/{preview_file}.",
        )(f)

    return decorate


def check_run_outputs(
    output, save_every: int | None, preview_dir: str | None, preview_file: str
) -> Output | None:
    """Refuse now, not after the run, what its outputs could not do; the preview's output
    (DIR/`preview_file`, None without --preview), refused too if it exists without --overwrite."""
    from m3d.errors import InputError

    if save_every and output.path is None:
        raise InputError("--save-every writes the checkpoint to OUTPUT: give -o PATH")
    if not preview_dir:
        return None
    if not Path(preview_dir).is_dir():
        if Path(preview_dir).exists():
            raise InputError(
                f"--preview {preview_dir}: is a file, not a folder; give the folder to write "
                f"{preview_file} in"
            )
        raise InputError(f"--preview {preview_dir}: no such folder; create it first")
    target = str(Path(preview_dir) / preview_file)
    return Output.prepare(target, binary=True, overwrite=output.overwrite)


class RunOutput:
    """Where a run's checkpoint goes: every --save-every iterations and on Ctrl-C (a resumable
    checkpoint), and at the end, over the run's own saves."""

    def __init__(self, output: Output, save_every: int | None) -> None:
        self.output, self.save_every = output, save_every or 0

    @property
    def on_save(self):
        """The stage's `on_save`; None without --save-every."""
        return self.save if self.save_every else None

    def save(self, checkpoint) -> None:
        from dataclasses import replace

        from m3d.cli.common import kept_on_interrupt

        self.write(checkpoint)
        self.output = replace(self.output, overwrite=True)  # the run's own file from now on
        name, iteration = self.output.name, checkpoint.manifest.lineage[-1].iterations
        kept_on_interrupt(
            f"saved {name} at iteration {iteration}; continue it with --resume {name}"
        )

    def write(self, checkpoint) -> None:
        from m3d.formats.checkpoint import checkpoint_to_bytes

        self.output.write(checkpoint_to_bytes(checkpoint))


def run_config(stage, resume, source: str | None, preset, device, values: dict, **not_resumed):
    """The config of a new run (the preset's, with the options given) or of the run saved in
    `resume` (its own, with --iters); options a resumed run cannot take are refused."""
    from m3d.errors import InputError
    from m3d.stages.config import default_preset, override, preset_config

    if resume is None:
        name = stage.__name__.rsplit(".", 1)[-1]
        return override(preset_config(preset or default_preset(device.type), name), values)
    given = sorted(k for k, v in {"preset": preset, **not_resumed}.items() if v is not None)
    if given:
        options = ", ".join("--" + k.replace("_", "-") for k in given)
        raise InputError(
            f"--resume {source}: a resumed run keeps its settings; leave out {options}"
        )
    return override(stage.recorded_config(resume, source), values)


def write_result(checkpoint, output: RunOutput, preview: Output | None, size: int):
    """The checkpoint, then the preview if asked: a preview that cannot be drawn or written
    loses nothing of the run."""
    output.write(checkpoint)
    if preview is not None:
        from m3d.formats.images import encode_image
        from m3d.render.turntable import preview_image
        from m3d.stages.field_mesh import checkpoint_viewable

        pixels = preview_image(checkpoint_viewable(checkpoint, preview.path.name), size=size)
        preview.write(encode_image(pixels.numpy()))


def pixel_prior_option(f):
    """--pixel-prior PRIOR: the pixel prior that scores a latent-prior stage's views too."""
    return click.option(
        "--pixel-prior",
        "pixel_value",
        default=None,
        metavar="PRIOR",
        help="The pixel prior that scores the views beside the latent prior, at --pixel-weight "
        "[default: the one that comes with --prior: builtin:pixel with the builtin latent "
        "prior, a personalized file's pixel part; none with other priors].",
    )(f)


def stage_pixel_prior(value: str | None, prior_value: str | None, prior, cfg, weight, device,
                      resumed: bool = False):  # fmt: skip
    """The pixel prior a latent-prior stage adds, and its name (None, "": none): --pixel-prior's
    `value`, else a resumed run's recorded one (a builtin one, or the file given as --prior: a
    checkpoint never makes m3d open a file), else the one that comes with the stage's prior;
    none for a pixel prior or a `pixel_weight` of 0. `weight` is the --pixel-weight given (None:
    not given)."""
    from m3d.errors import InputError
    from m3d.formats.manifest import PriorRef
    from m3d.priors.load import load_prior, pixel_companion, resume_prior

    if prior.space != "latent":
        if value is not None or weight:
            option = "--pixel-prior" if value is not None else f"--pixel-weight {weight:g}"
            raise InputError(f"{option}: --prior {prior_value} is a pixel prior; it scores alone")
        return None, ""
    if cfg.pixel_weight == 0:
        if value is not None:
            raise InputError("--pixel-prior: the run's pixel_weight is 0; give --pixel-weight W")
        return None, ""
    if value is None and resumed and cfg.pixel_prior:
        trusted = prior_value if cfg.pixel_prior == prior_value else None  # given as --prior
        recorded = PriorRef(cfg.pixel_prior, None)
        value = resume_prior(recorded, trusted, "pixel", "--pixel-prior")
    chosen = value or pixel_companion(prior_value)
    if chosen is None:
        if weight:
            raise InputError(
                f"--pixel-weight {weight:g}: no pixel prior comes with --prior {prior_value}; "
                "pass --pixel-prior PRIOR, or leave --pixel-weight out"
            )
        return None, ""
    pixel, _ = load_prior(chosen, "pixel", str(device))
    return pixel, chosen


def stage_prior(value: str | None, space: str, device):
    """The prior `--prior value` names, and what a checkpoint records of it."""
    from m3d.priors.load import load_prior, prior_ref

    prior, _ = load_prior(value, space, str(device))
    return prior, prior_ref(value, space)
