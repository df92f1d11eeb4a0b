"""`m3d prior`: look at a prior: `info` describes it, `sample` shows what it believes."""

import json

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import Output, output_options


def _prior_option(f):
    return click.option(
        "--prior",
        "prior_path",
        default=None,
        metavar="PRIOR",
        help="builtin:pixel (default), builtin:latent, a prior file, onnx:DIR or diffusers:PATH.",
    )(f)


@click.group(context_settings=CONTEXT_SETTINGS, short_help="Describe or sample a prior.")
def prior() -> None:
    """Describe a prior or sample images from it.

    PRIOR is builtin:pixel (the coarse stage's default, 32²), builtin:latent (the refine
    stage's, 128²), a prior file written by the training (`python -m training`), or onnx:DIR,
    a folder written by `m3d prior export-onnx` (the denoiser runs in ONNX Runtime).

    \b
    Examples:
      m3d prior info
      m3d prior sample "a red cube, front view" -o cube.png
      m3d prior sample "a red cube with white stripes, side view" --prior builtin:latent -o s.png
      m3d prior export-onnx -o pixel-onnx && m3d coarse "a red cube" --prior onnx:pixel-onnx
    """


@prior.command(context_settings=CONTEXT_SETTINGS, short_help="Describe a prior file as JSON.")
@_prior_option
@verbosity_options
def info(prior_path: str | None) -> None:
    """Print a prior's kind, space, resolution, size and vocabulary as JSON.

    \b
    Examples:
      m3d prior info | jq .resolution
      m3d prior info --prior builtin:latent
    """
    prior_model, record, source = _load(prior_path)
    from m3d.priors.builtin.text import vocabulary
    from m3d.priors.load import parse_prior

    backend = parse_prior(prior_path, "pixel").backend
    parameters = sum(p.numel() for m in prior_model.modules().values() for p in m.parameters())
    report = {
        "prior": source,
        "kind": {"file": "builtin"}.get(backend, backend),
        "space": prior_model.space,
        "resolution": prior_model.image_size,
        "parameters": parameters,
        "trained_steps": record.iterations if record else None,
        "vocabulary": list(vocabulary()[1:]) if record else None,  # None: free text
    }
    click.echo(json.dumps(report, indent=2, sort_keys=True))


@prior.command(context_settings=CONTEXT_SETTINGS, short_help="Sample images of a prompt to a PNG.")
@click.argument("prompt")
@_prior_option
@click.option(
    "-n",
    "--n",
    "--count",
    "count",
    type=click.IntRange(1, 64),
    default=8,
    show_default=True,
    help="Samples.",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option(
    "--steps", type=click.IntRange(2, 1000), default=50, show_default=True, help="DDIM steps."
)
@click.option(
    "--guidance-scale",
    type=float,
    default=None,
    help="Classifier-free guidance [default: the prior's own: builtin pixel 3, builtin latent 5, "
    "diffusers 7.5].",
)
@output_options
@verbosity_options
def sample(prompt, prior_path, count, seed, steps, guidance_scale, output_path, overwrite) -> None:
    """Sample COUNT images for PROMPT and write them side by side as a PNG (-o PATH).

    \b
    Examples:
      m3d prior sample "a red cube, front view" -o cube.png
      m3d prior sample "a mug with a red handle, side view" -n 4 -o mug.png
      m3d prior sample "a green torus with white dots, front view" --prior builtin:latent -o t.png
    """
    from m3d.errors import InputError

    if output_path in (None, "-"):
        raise InputError("m3d prior sample writes a PNG: give -o PATH.png")
    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    import torch

    from m3d.formats.images import encode_image
    from m3d.priors.sample import sample as draw

    prior_model, _, _ = _load(prior_path)
    images = draw(
        prior_model, [prompt] * count, torch.Generator().manual_seed(seed), steps, guidance_scale
    )
    row = torch.cat(list(images.permute(0, 2, 3, 1)), 1).numpy()
    output.write(encode_image(row))


@prior.command("export-onnx", context_settings=CONTEXT_SETTINGS,
               short_help="Write a prior's denoiser as ONNX.")  # fmt: skip
@_prior_option
@click.option("-o", "--output", "output_path", metavar="DIR", required=True,
              help="The folder to write (created; must not exist unless --overwrite).")  # fmt: skip
@click.option("--overwrite", is_flag=True, help="Replace DIR's files if it exists.")
@verbosity_options
def export_onnx(prior_path, output_path, overwrite) -> None:
    """Write PRIOR's denoiser as ONNX into the folder DIR, for `--prior onnx:DIR`.

    DIR gets denoiser.onnx, prior.m3d (the prior file, whose text encoder and autoencoder stay
    in torch) and onnx.json; for a diffusers pipeline (its U-Net is exported) onnx.json names
    the pipeline instead of a prior.m3d. Score distillation then runs the denoiser in ONNX
    Runtime, which is faster on a CPU (docs/performance.md); CUDA runs use its CUDA provider
    where installed.

    \b
    Examples:
      m3d prior export-onnx -o pixel-onnx
      m3d prior export-onnx --prior builtin:latent -o latent-onnx
      m3d coarse "a red cube" --prior onnx:pixel-onnx | m3d refine --prior onnx:latent-onnx
    """
    import shutil
    import tempfile
    from pathlib import Path

    from m3d.errors import InputError
    from m3d.priors.load import load_prior, parse_prior, shipped_weights
    from m3d.priors.onnx_prior import FILES, export_onnx

    target = Path(output_path)
    if target.exists() and not (overwrite and target.is_dir()):
        raise InputError(f"{output_path}: already exists; pass --overwrite to replace its files")
    if not target.parent.is_dir():
        raise InputError(f"{output_path}: folder {target.parent} does not exist; create it first")
    spec = parse_prior(prior_path, "pixel")
    if spec.backend == "onnx":
        raise InputError(f"--prior {prior_path}: is already an ONNX prior")
    prior_model, _ = load_prior(prior_path, "pixel")
    prior_bytes = None  # a diffusers folder stays where it is; onnx.json names it
    if spec.backend != "diffusers":
        source = shipped_weights(spec.target) if spec.backend == "builtin" else Path(spec.target)
        prior_bytes = source.read_bytes()
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=f".{target.name}.") as folder:
        export_onnx(prior_model, prior_bytes, spec.describe(), Path(folder))
        target.mkdir(exist_ok=True)
        for name in FILES:  # whole files only: each is moved in when complete
            if (Path(folder) / name).exists():
                shutil.move(str(Path(folder) / name), str(target / name))
    click.echo(f"export-onnx: wrote {output_path}/ ({', '.join(FILES)})", err=True)


def _load(value: str | None):
    """The prior, its training record and what to call it."""
    from m3d.priors.load import load_prior, parse_prior

    prior_model, checkpoint = load_prior(value, "pixel")
    record = checkpoint.manifest.lineage[-1] if checkpoint is not None else None
    return prior_model, record, parse_prior(value, "pixel").describe()
