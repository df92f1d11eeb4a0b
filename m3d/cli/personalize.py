"""`m3d personalize IMAGES... --token T --class-word W -o S.prior`: DreamBooth on a subject."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import output_options
from m3d.cli.options import config_options, given, preset_option, seed_option
from m3d.stages.config import PersonalizeConfig

OPTIONS = (
    "pixel_iters",
    "pixel_lr",
    "latent_iters",
    "latent_lr",
    "token_lr",
    "batch",
    "class_images",
    "prior_weight",
    "empty_prompts",
    "lora_rank",
    "lora_lr",
    "subject_span",
)
RESUMABLE = ("pixel_iters", "latent_iters")  # what a resumed run may change


@click.command(
    context_settings=CONTEXT_SETTINGS, short_help="Teach the priors a subject (DreamBooth)."
)
@click.argument("image_paths", metavar="IMAGES...", nargs=-1)
@click.option("--token", default=None, metavar="WORD", help="The identifier, e.g. '[V]'.")
@click.option(
    "--class-word", default=None, metavar="WORD", help="What kind of thing it is, e.g. mug."
)
@click.option(
    "--prior",
    "prior_value",
    default=None,
    metavar="PRIOR",
    help="builtin (default: both builtin priors), builtin:pixel, builtin:latent, or "
    "diffusers:PATH (Stable Diffusion: LoRA adapters).",
)
@preset_option
@config_options(PersonalizeConfig, OPTIONS)
@seed_option(default=None, help="Random seed [default: 0].")
@click.option(
    "--save-every",
    type=click.IntRange(1),
    default=None,
    metavar="N",
    help="Write a resumable prior file to OUTPUT every N iterations and on Ctrl-C.",
)
@click.option(
    "--resume", "resume_path", default=None, metavar="FILE", help="Continue the run saved in FILE."
)
@output_options
@verbosity_options
def personalize(image_paths, token, class_word, prior_value, preset, seed, save_every, resume_path,
                output_path, overwrite, **values) -> None:  # fmt: skip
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
    (docs/personalize.md).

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
    from m3d.cli.common import resolve_device
    from m3d.cli.io import Output, read_checkpoint
    from m3d.cli.runs import RunOutput, run_config
    from m3d.errors import InputError
    from m3d.priors.subject import read_subject
    from m3d.stages import personalize as stage

    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    if save_every and output.path is None:
        raise InputError("--save-every writes the prior file to OUTPUT: give -o PATH")
    if token is None or class_word is None:
        missing = "--token" if token is None else "--class-word"
        raise InputError(
            f"{missing} is required: e.g. --token '[V]' --class-word mug (the identifier, and "
            "the kind of thing the subject is)"
        )
    images = read_subject(list(image_paths))
    device = resolve_device()
    resume = resume_path and read_checkpoint(resume_path, ("prior",), needed_by="--resume")
    chosen = given(values, OPTIONS)
    fixed = {k: chosen.pop(k) for k in list(chosen) if resume and k not in RESUMABLE}
    cfg = run_config(stage, resume or None, resume_path, preset, device, chosen, seed=seed, **fixed)
    seed = (resume.manifest.seed or 0) if resume else (seed or 0)
    if prior_value is not None and prior_value.startswith("diffusers:"):
        bases, word, kind = _lora_request(prior_value, token, class_word, cfg, device)
    else:
        bases, kind = _builtin_bases(prior_value, device), stage.BUILTIN
        encode = next(iter(bases.values()))[0].encode_prompts
        word = stage.check_request(token, class_word, lambda p: encode(p, [""] * len(p)))
    out, phases = RunOutput(output, save_every), Phases()
    with phases:
        result = stage.run(
            images, cfg, bases, token=word, class_word=class_word.lower(),
            progress_for=phases.reporter, resume=resume or None, on_save=out.on_save,
            save_every=out.save_every, seed=seed, source=resume_path or "", device=str(device),
            kind=kind,
        )  # fmt: skip
    out.write(result)


def _builtin_bases(prior_value: str | None, device) -> dict:
    """The priors to personalize, by space: both builtin ones, or the one named."""
    from m3d.errors import InputError
    from m3d.priors.load import load_prior, parse_prior, prior_ref

    spec = parse_prior(prior_value, "pixel")
    if spec.backend == "onnx":
        raise InputError(
            f"--prior {prior_value}: an ONNX prior cannot be fine-tuned; personalize the prior "
            "it was exported from (builtin, or diffusers:PATH)"
        )
    spaces = ("pixel", "latent") if prior_value in (None, "", "builtin") else None
    if spaces is None and spec.backend == "builtin":
        spaces = (spec.target,)
    if spec.backend == "file":
        from m3d.formats.checkpoint import read_checkpoint_file
        from m3d.priors.personal import is_personal

        if is_personal(read_checkpoint_file(spec.target, ("prior",), needed_by="--prior")):
            raise InputError(
                f"--prior {prior_value}: already personalized; personalize the prior it was made "
                "from (builtin by default)"
            )
    bases = {}
    for space in spaces or ("pixel",):
        value = f"builtin:{space}" if spaces else prior_value
        prior, _ = load_prior(value, space, str(device))
        ref = prior_ref(value, prior.space)
        bases[prior.space] = (prior, {"id": ref.id, "sha256": ref.sha256})
    return bases


class Phases:
    """One progress reporter per phase of the run (class images, then each prior), each
    closed when the next begins."""

    def __init__(self) -> None:
        self.current = None

    def reporter(self, label: str):
        from m3d.cli.progress import command_progress

        self.close()
        self.current = command_progress(f"personalize {label}")
        return self.current

    def close(self) -> None:
        if self.current is not None:
            self.current.close()

    def __enter__(self) -> "Phases":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _lora_request(value: str, token: str, class_word: str, cfg, device):
    """The Stable Diffusion prior to personalize with LoRA adapters, the identifier (checked
    against its tokenizer) and the parts' maker."""
    from m3d.errors import InputError
    from m3d.priors import lora
    from m3d.priors.builtin.text import words_of
    from m3d.stages.personalize_lora import LoraParts

    prior = lora.stable_diffusion(value.split(":", 1)[1], str(device))
    if len(words_of(class_word)) != 1:
        raise InputError(f"--class-word {class_word!r}: give one word, e.g. --class-word dog")
    word = token.lower()
    vocabulary = prior.tokenizer.get_vocab()
    if len(words_of(word)) != 1 or word in vocabulary or f"{word}</w>" in vocabulary:
        raise InputError(
            f"--token {token!r} is already in the tokenizer's vocabulary (or is not one word); "
            "choose a word of its own, e.g. --token '[V]'"
        )
    bases = {"latent": (prior, lora.base_reference(prior.folder))}
    return bases, word, LoraParts(cfg.lora_rank)
