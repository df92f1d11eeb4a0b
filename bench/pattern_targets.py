"""Diagnostic: can a refine texture commit to a pattern when it is pulled towards image targets?

A field is extracted as `m3d refine` would (cpu preset); then only its volume texture is
optimized, geometry fixed, by pixel MSE towards a target made from each render by the latent
prior: the render is brought to noise level t (annealed linearly from --t-start to --t-end),
then denoised back with the prompt in --steps DDIM steps (classifier-free guidance against
--negative, empty by default). How the render reaches t is the question asked
(docs/performance.md, "Patterns"):

- `fresh`: fresh Gaussian noise, as SDS and SDEdit draw it;
- `consistent`: noise fixed in 3D (one Gaussian per cell of --cell world units, looked up at
  each latent pixel's surface point; `--rho` of its variance, the rest fresh);
- `inverted`: deterministic DDIM inversion of the render (unconditional, --steps steps up).

Prints one JSON line: the evaluator's scores and, for stripes, how much of the texture swings
between base and ink colours (`ink_sd`) and the amplitude of that swing at the world's period
along z (`at_period`; a full square wave gives 0.64, a plain texture 0).

    .venv/bin/python bench/pattern_targets.py FIELD "a red cube with white stripes" \
        --noise inverted [--iters 300] [--lr 2e-3] [--focal 1.2 1.8] [--out MESH]
"""

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

from m3d.cli.io import read_checkpoint  # noqa: E402
from m3d.formats.checkpoint import checkpoint_to_bytes  # noqa: E402
from m3d.priors.load import load_prior, prior_ref  # noqa: E402
from m3d.priors.protocol import add_noise, view_prompts  # noqa: E402
from m3d.priors.sample import denoise  # noqa: E402
from m3d.render.cameras import sample_cameras  # noqa: E402
from m3d.render.raster import edge_topology, interpolate, rasterize  # noqa: E402
from m3d.render.surface import render_surface  # noqa: E402
from m3d.stages import extract  # noqa: E402
from m3d.stages import refine as stage  # noqa: E402
from m3d.stages.config import PRESETS  # noqa: E402
from m3d.stages.scores import file_surface  # noqa: E402
from m3d.world import evaluate as world_eval  # noqa: E402
from m3d.world.appearance import COLORS, PERIOD  # noqa: E402
from m3d.world.captions import parse  # noqa: E402
from m3d.world.objects import OBJECTS  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("field")
    parser.add_argument("prompt")
    parser.add_argument("--noise", choices=("fresh", "consistent", "inverted"), default="fresh")
    parser.add_argument("--prior", default=None, help="A latent prior (default: builtin).")
    parser.add_argument("--iters", type=int, default=300)
    parser.add_argument("--guidance", type=float, default=7.5)
    parser.add_argument("--t-start", type=float, default=0.3)
    parser.add_argument("--t-end", type=float, default=0.1)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--focal", type=float, nargs=2, default=(1.2, 1.8))
    parser.add_argument("--cell", type=float, default=0.05)
    parser.add_argument("--rho", type=float, default=1.0)
    parser.add_argument("--negative", default="", help="Negative prompt of the guidance.")
    parser.add_argument("--out", default=None, help="Write the textured dmtet checkpoint here.")
    args = parser.parse_args()
    began = time.perf_counter()
    torch.manual_seed(0)
    field = read_checkpoint(args.field)
    dmtet = extract.run(field, source=args.field, cfg=PRESETS["cpu"].extract)
    prior = load_prior(args.prior, "latent")[0]
    cfg = replace(PRESETS["cpu"].refine, focal_range=tuple(args.focal))
    run = stage.start_run(
        dmtet,
        args.field,
        cfg,
        0,
        prior_ref(args.prior, "latent"),
        "cpu",
        args.prompt,
        field.manifest.negative_prompt,
    )
    model, generator = run.model, torch.Generator().manual_seed(0)
    optimizer = torch.optim.Adam(model.material.parameters(), lr=args.lr, eps=1e-15)
    with torch.no_grad():
        surface = model.dmtet.surface()
    topology = edge_topology(surface.faces)
    target = Targets(prior, args, surface, generator)
    for k in range(args.iters):
        t = args.t_start + (args.t_end - args.t_start) * k / max(args.iters - 1, 1)
        cameras = sample_cameras(cfg.batch, cfg, generator)
        mix = torch.rand(cfg.batch, generator=generator)
        images = render_surface(
            surface.vertices,
            surface.faces,
            model.material,
            model.background,
            cameras,
            cfg.resolution,
            ("soft",) * cfg.batch,
            mix,
            topology,
        ).images
        images = images.permute(0, 3, 1, 2)
        goal = target(images.detach(), view_prompts(args.prompt, cameras.view_labels()), t, cameras)
        loss = (images - goal).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    checkpoint = run.checkpoint(with_optimizer=False)
    path = args.out or str(Path(args.field).with_suffix(".targets.m3d"))
    Path(path).write_bytes(checkpoint_to_bytes(checkpoint))
    description = parse(args.prompt)
    mesh = file_surface(str(path))
    scores = world_eval.evaluate(mesh, description)
    emit(
        bench="pattern_targets",
        **{k: v for k, v in vars(args).items() if k != "out"},
        iou=scores.iou,
        color_error=scores.color_error,
        pattern_score=scores.pattern_score,
        **swing(mesh, description),
        seconds=time.perf_counter() - began,
    )


class Targets:
    """Denoised targets of renders, the noise reached by one of three routes."""

    def __init__(self, prior, args, surface, generator) -> None:
        self.prior, self.args, self.surface, self.generator = prior, args, surface, generator
        self.abar = prior.schedule.alphas_cumprod.double()
        channels, self.side = prior.latent_shape[0], prior.latent_shape[1]
        self.cells = int(4.0 / args.cell)  # over the texture's [-2, 2] cube
        shape = (channels, self.cells, self.cells, self.cells)
        self.field = torch.randn(shape, generator=torch.Generator().manual_seed(123))

    @torch.no_grad()
    def __call__(self, images, prompts, t: float, cameras):
        prior, args, abar = self.prior, self.args, self.abar
        x = prior.encode_images(images).double()
        top = int(t * prior.schedule.steps)
        embedding = prior.encode_prompts(prompts, [args.negative] * len(prompts))
        if args.noise == "inverted":  # up the unconditional path (the empty prompt)
            empty = prior.encode_prompts(prompts, [""] * len(prompts)).uncond
            up = torch.linspace(0, top, args.steps + 1).round().long().tolist()
            for a, b in zip(up[:-1], up[1:], strict=True):
                eps = prior.predict_noise(x.float(), torch.full((len(x),), a), empty)
                x0 = (x - (1 - abar[a]).sqrt() * eps.double()) / abar[a].sqrt()
                x = abar[b].sqrt() * x0 + (1 - abar[b]).sqrt() * eps.double()
        else:
            noise = self._noise(cameras, x.shape)
            x = add_noise(prior.schedule, x.float(), noise, torch.full((len(x),), top)).double()
        times = torch.linspace(top, 0, args.steps + 1).round().long()[:-1].tolist()
        x = denoise(prior, x, embedding, times, args.guidance)
        return prior.decode_latents(x.float()).clamp(0, 1)

    def _noise(self, cameras, shape):
        fresh = torch.randn(shape, generator=self.generator)
        if self.args.noise == "fresh":
            return fresh
        v, faces = self.surface.vertices, self.surface.faces
        clip = torch.einsum(
            "bij,vj->bvi",
            cameras.mvp(self.side, self.side).to(v),
            torch.cat([v, torch.ones_like(v[:, :1])], -1),
        )
        rast = rasterize(clip, faces, (self.side, self.side))
        points = interpolate(v[None], rast, faces)
        cell = ((points + 2.0) / self.args.cell).floor().long().clamp(0, self.cells - 1)
        fixed = self.field[:, cell[..., 0], cell[..., 1], cell[..., 2]].permute(1, 0, 2, 3)
        mixed = self.args.rho**0.5 * fixed + (1 - self.args.rho) ** 0.5 * fresh
        on = rast.mask[:, None].float()
        return on * mixed + (1 - on) * fresh


def swing(mesh, description) -> dict:
    """Stripes only: spread of the colour between base and ink, and its amplitude at PERIOD."""
    if description.pattern != "stripes":
        return {}
    points, colors = world_eval._sample(mesh, 40000, torch.Generator().manual_seed(0))
    base = torch.tensor(COLORS[description.color_of(OBJECTS[description.object].main)])
    axis = torch.tensor(COLORS[description.pattern_color]) - base
    share = ((colors.float() - base) @ axis) / (axis @ axis)
    phase = torch.exp(2j * math.pi * points[:, 2].float() / PERIOD)
    amplitude = 2 * ((share - share.mean()) * phase).mean().abs()
    return {
        "ink_mean": share.mean().item(),
        "ink_sd": share.std().item(),
        "at_period": amplitude.item(),
    }


if __name__ == "__main__":
    main()
