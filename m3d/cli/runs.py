"""What the optimizing commands (coarse, edit, refine, personalize) share: the --preview,
--save-every and --resume options, their up-front checks, saving as the run goes, and writing
the result. Which inputs a run takes is the stage's to decide (its `resolve`)."""

from dataclasses import dataclass, replace
from pathlib import Path

import click

from m3d.cli.common import kept_on_interrupt, resolve_device
from m3d.cli.io import Output, read_checkpoint
from m3d.cli.options import count
from m3d.errors import InputError

RESUME = "Continue the run saved in CKPT (with --iters: up to that many)."


def run_options(preview_file: str | None, resumed="CKPT", saved="checkpoint", resume=RESUME):
    """--preview DIR (writes DIR/`preview_file`; None: no preview), --save-every N (of the
    `saved`) and --resume `resumed` (its help: `resume`)."""

    def decorate(f):
        f = click.option(
            "--resume",
            "resume_path",
            default=None,
            metavar=resumed,
            help=resume,
        )(f)
        f = click.option(
            "--save-every",
            type=count(),
            default=None,
            metavar="N",
            help=f"Write a resumable {saved} to OUTPUT every N iterations and on Ctrl-C.",
        )(f)
        if preview_file is None:
            return f
        return click.option(
            "--preview",
            "preview_dir",
            default=None,
            metavar="DIR",
            help=f"Also write a turntable of the result as DIR/{preview_file}.",
        )(f)

    return decorate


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


GIVEN = {
    "prompt": "prompt",
    "negative_prompt": "negative_prompt",
    "seed": "seed",
    "preset": "preset",
    "prior_value": "prior",
    "pixel_value": "pixel_prior",
    "input_path": "input",
    "resume_path": "resume",
    "style_path": "style",
    "reference_paths": "references",
}
"""The command parameters that are not config options: the `Given` field each one fills."""


@dataclass
class Run:
    """A run's outputs, prepared before it starts (refused now, not after the run, when they
    could not be written): the result, the saves as it goes, the preview."""

    label: str
    output: Output
    every: int
    preview: Output | None
    saved: bool = False  # a save of this run is in OUTPUT

    @classmethod
    def prepare(cls, label: str, params: dict, preview: str | None = None, saved="checkpoint"):
        """The outputs a command's parameters name (taken out of `params`): -o, --overwrite,
        --save-every (of the `saved`) and --preview DIR (`preview`: its file name there)."""
        overwrite, every = params.pop("overwrite"), params.pop("save_every", None) or 0
        output = Output.prepare(params.pop("output_path"), binary=True, overwrite=overwrite)
        if every and output.path is None:
            raise InputError(f"--save-every writes the {saved} to OUTPUT: give -o PATH")
        folder, shown = params.pop("preview_dir", None), None
        if folder:
            if Path(folder).exists() and not Path(folder).is_dir():
                raise InputError(
                    f"--preview {folder}: is a file, not a folder; give the folder to write "
                    f"{preview} in"
                )
            if not Path(folder).is_dir():
                raise InputError(f"--preview {folder}: no such folder; create it first")
            shown = Output.prepare(str(Path(folder) / preview), binary=True, overwrite=overwrite)
        return cls(label, output, every, shown)

    def given(self, params: dict):
        """What the user gave the stage: the command's other parameters (the rest are config
        options by field name), read on the current --device, stdin included."""
        from m3d.stages.request import Given

        named = {key: params.pop(option, None) for option, key in GIVEN.items()}
        device = str(resolve_device())
        return Given(**named, options=params, device=device, read=read_checkpoint)

    def saving(self):
        """The stage's `saving`: every --save-every iterations and on Ctrl-C; None without."""
        from m3d.stages.runner import Saving

        return Saving(self.save, self.every) if self.every else None

    def save(self, checkpoint) -> None:
        self.write(checkpoint)
        self.output = replace(self.output, overwrite=True)  # the run's own file from now on
        self.saved = True
        name, iteration = self.output.name, checkpoint.manifest.lineage[-1].iterations
        kept_on_interrupt(
            f"saved {name} at iteration {iteration}; continue it with --resume {name}"
        )

    def write(self, checkpoint) -> None:
        from m3d.formats.checkpoint import checkpoint_to_bytes

        self.output.write(checkpoint_to_bytes(checkpoint))

    def finish(self, stage, request) -> None:
        """Run the stage on `request` with the command's progress, then write the checkpoint
        and the preview if asked (a preview that cannot be drawn or written loses nothing)."""
        from m3d.cli.progress import command_progress
        from m3d.errors import CollapsedError

        try:
            with command_progress(self.label) as progress:
                result = stage.run(request, progress=progress, saving=self.saving())
        except CollapsedError:
            if self.saved:  # a collapsed run leaves nothing, not even its saves
                self.output.path.unlink(missing_ok=True)
            raise
        self.write(result)
        if self.preview is not None:
            from m3d.stages.config import PREVIEW_SIZES
            from m3d.stages.views import preview_bytes

            size = PREVIEW_SIZES[self.label]
            self.preview.write(preview_bytes(result, self.preview.path.name, size))
