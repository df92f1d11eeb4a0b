"""Small valid checkpoints of every kind, DMTet grids and tiny priors, shared by the tests and the
test helper script; a figure mesh that tells its up and front apart."""

import json
from dataclasses import replace

import numpy as np
import torch

from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import Manifest, PriorRef, StageRecord


def _mlp(prefix: str, out: int, hidden: int, inputs: int, g: torch.Generator) -> dict:
    return {
        f"{prefix}.hidden.weight": torch.randn(hidden, inputs, generator=g),
        f"{prefix}.hidden.bias": torch.randn(hidden, generator=g),
        f"{prefix}.out.weight": torch.randn(out, hidden, generator=g),
        f"{prefix}.out.bias": torch.randn(out, generator=g),
    }


TINY_GRID = 4  # the extract grid of a tiny dmtet checkpoint: (4 + 1)³ vertices


def tiny_tensors(kind: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors of the sizes `tiny_checkpoint`'s lineage asks for."""
    g = torch.Generator().manual_seed(seed)
    background = _mlp("background", 3, 4, 15, g)
    if kind == "field":
        return {
            "geometry.encoding": torch.randn(64, 2, generator=g),
            **_mlp("geometry.density_albedo", 4, 8, 4, g),
            **_mlp("geometry.normal", 3, 8, 4, g),
            **background,
            "occupancy.density": torch.rand(4, 4, 4, generator=g),
        }
    if kind == "dmtet":
        return {
            "box": torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]),
            "sdf": torch.randn((TINY_GRID + 1) ** 3, generator=g),
            "deformation": torch.randn((TINY_GRID + 1) ** 3, 3, generator=g),
            "material.encoding": torch.randn(64, 2, generator=g),
            **_mlp("material.albedo", 3, 8, 4, g),
            **background,
        }
    if kind == "prior":
        return {"denoiser.conv.weight": torch.randn(4, 4, 3, 3, generator=g)}
    raise ValueError(kind)


def _tiny_coarse_config() -> dict:
    """The cpu preset's coarse config with the sizes of `tiny_tensors`: a hash grid of 2 levels
    of 32 entries of 2 features, MLPs of 8 hidden units, a background of 4, occupancy 4³."""
    from dataclasses import replace

    from m3d.stages.config import PRESETS, config_to_dict

    cfg = replace(PRESETS["cpu"].coarse, iters=2, guidance_scale=2.0, hash_levels=2)
    cfg = replace(cfg, hash_log2_size=5, hash_features=2, mlp_hidden=8, background_hidden=4)
    return config_to_dict(replace(cfg, occupancy_resolution=4))


def tiny_checkpoint(kind: str = "field", seed: int = 0) -> Checkpoint:
    """A small checkpoint of `kind` whose tensors have the sizes its lineage asks for (a field's
    coarse record; a dmtet's coarse and extract records); random values."""
    from m3d.stages.config import ExtractConfig, config_to_dict

    lineage = (
        StageRecord(stage="coarse", config=_tiny_coarse_config(), iterations=2, seconds=0.5),
    )
    if kind == "dmtet":
        extract = config_to_dict(ExtractConfig(grid=TINY_GRID, threshold="2"))
        lineage += (StageRecord(stage="extract", config=extract),)
    manifest = Manifest(
        kind=kind,
        prompt="a red cube",
        negative_prompt="blurry",
        prior=PriorRef(id="builtin:pixel", sha256="0" * 64),
        seed=seed,
        lineage=lineage,
    )
    return Checkpoint(manifest=manifest, tensors=tiny_tensors(kind, seed))


def sphere_field_checkpoint(seed: int = 0, rgb_logits=(2.0, -2.0, -2.0)) -> Checkpoint:
    """A fresh coarse field whose MLP outputs are zero: density softplus(10 (1 - |x| / 0.5)),
    albedo sigmoid(`rgb_logits`) everywhere (red by default), i.e. a sphere of known radius at
    any level."""
    from dataclasses import replace

    from m3d.stages.coarse import start_run
    from m3d.stages.config import PRESETS

    cfg = replace(
        PRESETS["cpu"].coarse,
        iters=1,
        batch=1,
        resolution=16,
        samples_per_ray=64,
        occupancy_resolution=16,
    )
    run = start_run("a red sphere", cfg, seed=seed, prior_ref=PriorRef("test"))
    with torch.no_grad():
        run.geometry.density_albedo.out.weight.zero_()
        run.geometry.density_albedo.out.bias.copy_(torch.tensor([0.0, *rgb_logits]))
    return run.checkpoint(with_optimizer=False)


def sphere_dmtet(resolution: int = 16, radius: float = 0.5):
    """A DMTet grid on [-0.8, 0.8]^3 whose SDF is that of a sphere of `radius`."""
    from m3d.geometry.dmtet import DMTet

    dmtet = DMTet(resolution, torch.full((3,), -0.8), torch.full((3,), 0.8))
    with torch.no_grad():
        dmtet.sdf.copy_(dmtet.rest_positions.norm(dim=-1) - radius)
    return dmtet


def sphere_dmtet_checkpoint(grid: int = 12) -> Checkpoint:
    """The dmtet checkpoint that `extract` makes of `sphere_field_checkpoint()` at level 2."""
    from m3d.stages import extract
    from m3d.stages.config import ExtractConfig

    return extract.run(
        sphere_field_checkpoint(), source="f.m3d", cfg=ExtractConfig(grid=grid, threshold="2")
    )


def loaded(model, name: str = "test"):
    """`model` as a stage takes a prior: named `name`, recorded as PriorRef(name)."""
    from m3d.priors.load import LoadedPrior

    return LoadedPrior(model, name, PriorRef(name))


def tiny_pixel_config():
    """The config of a small builtin pixel prior (16x16 images)."""
    from m3d.priors.builtin.model import BuiltinConfig

    return BuiltinConfig(image_size=16, widths=(16, 32, 64), text_width=32, text_layers=1, heads=2)


def tiny_pixel_prior():
    """A small random builtin pixel prior (16x16 images), frozen, whose SDS gradients are not
    zero."""
    from m3d.priors.builtin.model import BuiltinPixelPrior

    torch.manual_seed(0)
    prior = BuiltinPixelPrior(tiny_pixel_config())
    with torch.no_grad():  # a denoiser with an opinion, so that SDS gradients are not zero
        prior.denoiser.out[-1].weight.normal_(0, 0.05)
    for module in prior.modules().values():
        module.eval().requires_grad_(False)
    return prior


def tiny_latent_prior():
    """A small random builtin latent prior (32x32 images, 8x8 latents), frozen, whose SDS
    gradients are not zero."""
    from m3d.priors.builtin.model import BuiltinLatentPrior, LatentConfig

    torch.manual_seed(0)
    prior = BuiltinLatentPrior(
        LatentConfig(
            image_size=32,
            widths=(16, 32, 64),
            text_width=32,
            text_layers=1,
            heads=2,
            vae_width=16,
            vae_blocks=1,
            latent_channels=4,
        )
    )
    with torch.no_grad():  # a denoiser with an opinion, so that SDS gradients are not zero
        prior.denoiser.out[-1].weight.normal_(0, 0.05)
    for module in prior.modules().values():
        module.eval().requires_grad_(False)
    return prior


def tiny_referenced_prior(latent: bool = False):
    """`tiny_pixel_prior` (or `tiny_latent_prior`) that also reads reference images (its fresh
    encoder's tokens change its predictions)."""
    from m3d.priors.builtin.model import with_branches

    plain = tiny_latent_prior() if latent else tiny_pixel_prior()
    torch.manual_seed(1)
    prior = with_branches(plain, reference=True)
    for module in prior.modules().values():
        module.eval().requires_grad_(False)
    return prior


def prior_file(path, prior, config_changes: dict | None = None):
    """A builtin prior written as a prior file (`--prior PATH`), as its recipe records it (with
    `config_changes` to its recorded config)."""
    from m3d.formats.checkpoint import Checkpoint, checkpoint_to_bytes
    from m3d.formats.configs import config_to_dict
    from m3d.formats.manifest import Manifest, StageRecord
    from m3d.priors.builtin.model import LATENT_RECIPE, PIXEL_RECIPE

    recipe = PIXEL_RECIPE if prior.space == "pixel" else LATENT_RECIPE
    record = StageRecord(recipe, {"prior": config_to_dict(prior.config) | (config_changes or {})})
    tensors = {
        f"{name}.{key}": value.contiguous()
        for name, module in prior.modules().items()
        for key, value in module.state_dict().items()
    }
    path.write_bytes(checkpoint_to_bytes(Checkpoint(Manifest("prior", lineage=(record,)), tensors)))
    return path


FIGURE_CENTRE = (0.1, 0.2, 0.3)


def figure_albedo(points: torch.Tensor) -> torch.Tensor:
    """The figure's colours: red in front of its centre (world +X), blue behind."""
    front = (points[:, :1] > FIGURE_CENTRE[0]).float()
    return torch.cat([front, 0.1 + 0 * front, 1 - front], 1)


def figure_mesh(texture_size: int = 64):
    """A textured `ExportMesh` in the world frame that tells up from down, front from back and
    left from right: a box 0.4 deep (x), 0.6 wide (y) and 1.0 tall (z) centred at FIGURE_CENTRE,
    with a nose 0.2 tall sticking out of its front (+X) and an ear 0.4 tall on its +Y side (the
    right, seen from the front); red in front, blue behind (`figure_albedo`)."""
    import trimesh

    from m3d.stages.config import ExportConfig
    from m3d.stages.export import textured

    body = trimesh.creation.box((0.4, 0.6, 1.0))
    nose = trimesh.creation.box((0.2, 0.2, 0.2))
    nose.apply_translation((0.3, 0.0, 0.2))
    ear = trimesh.creation.box((0.1, 0.1, 0.4))
    ear.apply_translation((0.0, 0.35, 0.0))
    both = trimesh.util.concatenate([body, nose, ear])
    both.apply_translation(FIGURE_CENTRE)
    return textured(
        np.asarray(both.vertices),
        np.asarray(both.faces),
        figure_albedo,
        ExportConfig(texture_size=texture_size),
    )


LETTERS = "abcdefghijklmnopqrstuvwxyz"


def _tokenizer(folder):
    """A CLIP tokenizer whose vocabulary (written here) spells every word letter by letter."""
    from transformers import CLIPTokenizer

    tokens = ["<|startoftext|>", "<|endoftext|>", "!", ","] + list(LETTERS)
    tokens += [f"{c}</w>" for c in LETTERS + ",!"]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.json").write_text(json.dumps({t: i for i, t in enumerate(tokens)}))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(
        str(folder / "vocab.json"),
        str(folder / "merges.txt"),
        model_max_length=24,
        pad_token="!",
    )


def _text_encoder(vocabulary: int):
    from transformers import CLIPTextConfig, CLIPTextModel

    config = CLIPTextConfig(
        vocab_size=vocabulary,
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        max_position_embeddings=24,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=2,
    )
    return CLIPTextModel(config)


def _unet(channels_in: int, channels_out: int, size: int):
    from diffusers import UNet2DConditionModel

    return UNet2DConditionModel(
        sample_size=size,
        in_channels=channels_in,
        out_channels=channels_out,
        block_out_channels=(8, 16),
        layers_per_block=1,
        norm_num_groups=4,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=16,
        attention_head_dim=2,
    )


def paper_sized_stable_diffusion(folder):
    """A tiny random Stable Diffusion pipeline of the paper's refine sizes, saved with
    save_pretrained in `folder`: 512² images through a VAE that downsamples 8 times (as SD's
    does) to 4 x 64 x 64 latents, a U-Net of 8 and 16 channels, the letter tokenizer."""
    from diffusers import AutoencoderKL, DDPMScheduler, StableDiffusionPipeline

    torch.manual_seed(0)
    tokenizer = _tokenizer(folder.parent / f"{folder.name}-vocab")
    vae = AutoencoderKL(
        latent_channels=4,
        block_out_channels=(8, 8, 8, 8),
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        norm_num_groups=4,
        sample_size=512,
    )
    scheduler = DDPMScheduler(
        beta_schedule="scaled_linear",
        beta_start=0.00085,
        beta_end=0.012,
        clip_sample=False,
        steps_offset=1,
    )
    pipeline = StableDiffusionPipeline(
        vae=vae,
        text_encoder=_text_encoder(len(tokenizer)),
        tokenizer=tokenizer,
        unet=_unet(4, 4, 64),
        scheduler=scheduler,
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    )
    pipeline.save_pretrained(folder)
    return folder


def tiny_pipelines(root):
    """A tiny Stable Diffusion pipeline (latents 4 x 8 x 8 of 16² images) and a tiny IF-like
    stage I pipeline (16² pixels, learned-variance output), saved with save_pretrained under
    `root` (as sd/ and if/)."""
    from diffusers import AutoencoderKL, DDPMScheduler, IFPipeline, StableDiffusionPipeline

    root.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    tokenizer = _tokenizer(root / "vocab")
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        block_out_channels=(8, 16),
        down_block_types=("DownEncoderBlock2D",) * 2,
        up_block_types=("UpDecoderBlock2D",) * 2,
        norm_num_groups=4,
        sample_size=16,
    )
    scheduler = DDPMScheduler(
        beta_schedule="scaled_linear",
        beta_start=0.00085,
        beta_end=0.012,
        clip_sample=False,
        steps_offset=1,
    )
    sd = StableDiffusionPipeline(
        vae=vae,
        text_encoder=_text_encoder(len(tokenizer)),
        tokenizer=tokenizer,
        unet=_unet(4, 4, 8),
        scheduler=scheduler,
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    )
    sd.save_pretrained(root / "sd")
    deepfloyd = IFPipeline(
        tokenizer=tokenizer,
        text_encoder=_text_encoder(len(tokenizer)),
        unet=_unet(3, 6, 16),
        scheduler=DDPMScheduler(beta_schedule="squaredcos_cap_v2", steps_offset=1),
        safety_checker=None,
        feature_extractor=None,
        watermarker=None,
        requires_safety_checker=False,
    )
    deepfloyd.save_pretrained(root / "if")
    return root


def tiny_ip_adapter(folder, pipeline):
    """A tiny random IP-Adapter for the Stable Diffusion pipeline folder `pipeline` (as
    `tiny_pipelines` writes it), in `folder`: ip-adapter.safetensors (the image projection to 4
    tokens, and the keys and values of each cross-attention layer) and image_encoder/, a tiny
    random CLIP image encoder (16² images, embeddings of 12)."""
    from diffusers import UNet2DConditionModel
    from safetensors.torch import save_file
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    torch.manual_seed(0)
    folder.mkdir(parents=True, exist_ok=True)
    config = CLIPVisionConfig(
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        image_size=16,
        patch_size=8,
        projection_dim=12,
    )
    CLIPVisionModelWithProjection(config).save_pretrained(folder / "image_encoder")
    unet = UNet2DConditionModel.from_pretrained(pipeline / "unet")
    g = torch.Generator().manual_seed(0)
    cross = unet.config.cross_attention_dim
    tensors = {
        "image_proj.proj.weight": torch.randn(4 * cross, 12, generator=g),
        "image_proj.proj.bias": torch.randn(4 * cross, generator=g),
        "image_proj.norm.weight": torch.ones(cross),
        "image_proj.norm.bias": torch.zeros(cross),
    }
    key = 1  # diffusers numbers the cross-attention layers 1, 3, 5, ...
    for name in unet.attn_processors:
        if name.endswith("attn2.processor"):
            width = unet.get_submodule(name.removesuffix(".processor")).to_k.weight.shape[0]
            for part in ("to_k_ip", "to_v_ip"):
                tensors[f"ip_adapter.{key}.{part}.weight"] = torch.randn(width, cross, generator=g)
            key += 2
    save_file(tensors, folder / "ip-adapter.safetensors")
    return folder


def batch_folder(folder, entries: list[dict], turntable: bytes, failed=()):
    """A batch's OUTDIR as `m3d batch` leaves it, without running its jobs: the jobs of a job
    file of `entries` (read by m3d.batch.jobs), each in its folder with the record that
    m3d.batch.pipeline writes (its files named by their paths in OUTDIR): done, with
    `turntable` (PNG bytes) as its turntable, scores and times that differ from job to job; or,
    named in `failed`, failed with a one-line error. Returns OUTDIR (folder/out)."""
    import json

    from m3d.batch.jobs import read_jobs
    from m3d.batch.records import in_batch
    from m3d.formats.mesh_export import slug

    jobs_file = folder / "jobs.jsonl"
    jobs_file.write_text("".join(json.dumps(entry) + "\n" for entry in entries))
    out = folder / "out"
    for i, job in enumerate(read_jobs(jobs_file)):
        (out / job.id).mkdir(parents=True)
        seconds = {"coarse": 20.0 + i, "refine": 30.0 + 2 * i}
        total = sum(seconds.values())
        times = {"seconds": seconds, "total_s": total, "wall_s": total + 1}
        record = {**job.record(), "ran_on": {"host": "builder"}, **times}
        if job.name in failed:
            error = f"m3d refine: error: --threshold '<999>' leaves no surface of {job.name}"
            record.update(status="failed", error=error, files=[])
        else:
            stem = slug(job.name)
            (out / job.id / f"{stem}.turntable.png").write_bytes(turntable)
            glb = in_batch(job.id, f"{stem}.glb")
            scores = {"iou": round(0.9 - 0.37 * i % 0.5, 3), "color_error": 2.0 + 1.5 * i}
            scores["input"] = glb
            if job.source is not None:
                scores["iou_against"] = 0.8
            files = {"files": [glb], "turntable": in_batch(job.id, f"{stem}.turntable.png")}
            record.update(status="done", error=None, scores=scores, viewed=glb, **files)
        (out / job.id / "job.json").write_text(json.dumps(record, indent=1))
    return out


def small_coarse_config(**changes):
    """The `cpu` preset's coarse config at a test's size (4 iterations of one 16² view, 64
    samples a ray, a 16³ occupancy grid updated every other iteration), with `changes`."""
    from m3d.stages.config import PRESETS

    small = {
        "iters": 4,
        "batch": 1,
        "resolution": 16,
        "samples_per_ray": 64,
        "occupancy_resolution": 16,
        "occupancy_update_every": 2,
    }
    return replace(PRESETS["cpu"].coarse, **(small | changes))
