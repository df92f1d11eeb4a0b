"""`m3d prior export-onnx`: a prior's denoiser as an ONNX prior folder, for `--prior onnx:DIR`."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.prior_option import prior_option


@click.command(
    "export-onnx", context_settings=CONTEXT_SETTINGS, short_help="Write a prior's denoiser as ONNX."
)
@prior_option
@click.option(
    "-o",
    "--output",
    "output_path",
    metavar="DIR",
    required=True,
    help="The folder to write (created; must not exist unless --overwrite).",
)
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
    from m3d.formats.onnx_folder import check_target, write_folder
    from m3d.priors.onnx_prior import onnx_files

    check_target(output_path, overwrite=overwrite)  # before the export's work
    _refuse_personalized(prior_path)
    files = onnx_files(prior_path)
    write_folder(output_path, files, overwrite=overwrite)
    click.echo(f"export-onnx: wrote {output_path}/ ({', '.join(files)})", err=True)


def _refuse_personalized(prior_path: str | None) -> None:
    """A personalized file has a part per space, which one ONNX folder cannot hold."""
    from m3d.priors.load import parse_prior

    if not prior_path or parse_prior(prior_path, "pixel").backend != "file":
        return
    from m3d.errors import InputError
    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.priors.personal import is_personal

    if is_personal(read_checkpoint_file(prior_path, ("prior",), needed_by="--prior")):
        raise InputError(
            f"--prior {prior_path}: a personalized prior cannot be exported to ONNX; use the "
            "file itself as --prior"
        )
