"""One SDS step with the denoiser in ONNX Runtime against torch, side by side in one run.

The target: on this CPU the SDS step (the guided pair of one view, backward to the image
included) with `--prior onnx:DIR` at least 1.5 times faster than with the torch denoiser. Both
run the same builtin prior (pixel: 32² image; latent: 128² image through the differentiable
VAE encoder), exported by the real `m3d prior export-onnx`, on `--threads` threads. Medians of
`--repeats` steps, the two backends alternating; the outputs are also compared (largest
difference of the noise prediction).

    .venv/bin/python bench/onnx_sds.py [--threads 1 2] [--repeats 100]
"""

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

from m3d.priors.load import load_prior  # noqa: E402
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds  # noqa: E402

M3D = Path(sys.executable).parent / "m3d"


def sds_step(prior):
    size = prior.image_size
    view = torch.rand(1, 3, size, size, requires_grad=True)
    generator = torch.Generator().manual_seed(0)

    def step():
        sds(
            prior,
            view,
            ["a red cube, front view"],
            SDSConfig(100.0, TimestepRange(), "uniform"),
            generator,
        ).loss.backward()

    return step


def interleaved_seconds(first, second, repeats: int) -> tuple[float, float]:
    """Medians of alternating timings, so that a slow spell of the machine hits both."""
    times = ([], [])
    for _ in range(3):
        first(), second()
    for _ in range(repeats):
        for fn, out in ((first, times[0]), (second, times[1])):
            start = time.perf_counter()
            fn()
            out.append(time.perf_counter() - start)
    return statistics.median(times[0]), statistics.median(times[1])


def largest_difference(torch_prior, onnx_prior) -> float:
    shape = torch_prior.latent_shape if torch_prior.space == "latent" else None
    shape = shape or (3, torch_prior.image_size, torch_prior.image_size)
    noisy = torch.randn(4, *shape, generator=torch.Generator().manual_seed(1))
    t = torch.tensor([20, 300, 600, 980])
    text = torch_prior.encode_prompts(["a red cube"] * 4, [""] * 4).cond
    with torch.no_grad():
        a = torch_prior.predict_noise(noisy, t, text)
        b = onnx_prior.predict_noise(noisy, t, text)
    return float((a - b).abs().max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=100)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        for space in ("pixel", "latent"):
            exported = Path(folder) / space
            subprocess.run(
                [
                    str(M3D),
                    "prior",
                    "export-onnx",
                    "--prior",
                    f"builtin:{space}",
                    "-o",
                    str(exported),
                    "-q",
                ],
                check=True,
            )
            for threads in args.threads:
                torch.set_num_threads(threads)
                torch_prior, _ = load_prior(f"builtin:{space}", space)
                onnx_prior, _ = load_prior(f"onnx:{exported}", space)
                torch_s, onnx_s = interleaved_seconds(
                    sds_step(torch_prior), sds_step(onnx_prior), args.repeats
                )
                emit(
                    bench="onnx_sds",
                    prior=space,
                    threads=threads,
                    torch_ms=round(1000 * torch_s, 2),
                    onnx_ms=round(1000 * onnx_s, 2),
                    speedup=round(torch_s / onnx_s, 2),
                    goal=1.5,
                    max_difference=largest_difference(torch_prior, onnx_prior),
                )


if __name__ == "__main__":
    main()
