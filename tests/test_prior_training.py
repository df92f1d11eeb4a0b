"""The builtin prior training recipe: held-out split, deterministic data, exact resume."""

import sys
from pathlib import Path

import torch
from builders import tiny_pixel_config
from helpers import assert_resume_is_exact

from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.priors.builtin.model import BuiltinPixelPrior
from m3d.stages.loop import generator_for
from m3d.world.captions import all_descriptions, parse
from m3d.world.objects import OBJECTS
from training.pools import _training_pool, split, training_batch
from training.recipes import PixelRecipe, TrainConfig
from training.run import named_parameters, start, train

ROOT = Path(__file__).resolve().parents[1]  # where `python -m training` finds the package


def test_a_fifth_of_the_combinations_is_held_out_from_training():
    descriptions = all_descriptions()
    held = [d for d in descriptions if split(d) == "heldout"]
    assert 0.12 < len(held) / len(descriptions) < 0.28
    assert not set(held) & set(_training_pool())
    assert {d.object for d in held} == set(OBJECTS), "every object has held-out captions"
    # A pattern does not move a caption across the split: the colour x object pair decides.
    assert split(parse("a red cube")) == split(parse("a red cube with white stripes"))


def test_training_batches_are_deterministic_per_step():
    a, b = (training_batch(generator_for(0, 3), 16, 2, 2) for _ in range(2))
    c = training_batch(generator_for(0, 4), 16, 2, 2)
    assert torch.equal(a.images, b.images) and a.prompts == b.prompts
    assert not torch.equal(a.images, c.images)
    assert a.images.shape == (4, 3, 16, 16) and all(
        p == "" or p.endswith(" view") for p in a.prompts
    )


TINY = tiny_pixel_config()


def _fresh(cfg):
    torch.manual_seed(cfg.seed)
    return start(PixelRecipe(BuiltinPixelPrior(TINY), cfg))


def test_resumed_training_equals_uninterrupted_training():
    assert_resume_is_exact(lambda: _fresh(TrainConfig(steps=4, scenes=2, views=2, lr=1e-3)))


def test_a_trained_prior_loads_and_ships_its_moving_average():
    from m3d.priors.builtin.model import load_builtin_prior
    from training.ship import shippable

    run = train(_fresh(TrainConfig(steps=3, scenes=1, views=2, lr=1e-2, ema=0.5)))
    checkpoint = checkpoint_from_bytes(checkpoint_to_bytes(run.checkpoint()), "x.prior")
    name = next(n for n in run.ema if n.startswith("denoiser."))
    average, last = run.ema[name], named_parameters(run.recipe)[name].detach()
    assert not torch.allclose(average, last)
    loaded = load_builtin_prior(checkpoint, "x.prior")
    assert torch.equal(dict(loaded.denoiser.named_parameters())[name[9:]], average)
    shipped = shippable(checkpoint)
    assert not any(n.startswith(("ema.", "optim.")) for n in shipped.tensors)
    assert torch.equal(shipped.tensors[name], average.half())
    as_left = shippable(checkpoint, last=True)  # --last: the last weights
    assert not any(n.startswith(("ema.", "optim.")) for n in as_left.tensors)
    assert torch.equal(as_left.tensors[name], last.half())


def test_training_command_writes_a_prior_file_and_resumes(tmp_path, m3d):
    from helpers import run

    out = tmp_path / "pixel.prior"
    base = [
        sys.executable,
        "-m",
        "training",
        "pixel",
        "--size",
        "16",
        "-o",
        str(out),
    ]
    first = run([*base, "--steps", "1"], cwd=ROOT)
    assert first.returncode == 0, first.stderr
    assert "train pixel: iteration 1/1" in first.stderr.decode()
    refused = run([*base, "--steps", "2"], cwd=ROOT)
    assert refused.returncode == 2 and "already exists" in refused.stderr.decode()
    cameras = run([*base, "--steps", "2", "--focal-range", "1", "2", "--overwrite"], cwd=ROOT)
    assert cameras.returncode == 2 and "only the latent recipe" in cameras.stderr.decode()
    pool = run(
        [*base, "--steps", "2", "--pool-cache", str(tmp_path / "pools"), "--overwrite"], cwd=ROOT
    )
    assert pool.returncode == 2 and "--pool-cache: the pixel recipe" in pool.stderr.decode()
    again = run([*base, "--steps", "2", "--resume", str(out), "--overwrite"], cwd=ROOT)
    assert again.returncode == 0, again.stderr
    assert "iteration 2/2" in again.stderr.decode() and "iteration 1/2" not in again.stderr.decode()
    info = m3d("info", str(out))
    assert info.returncode == 0 and b'"kind": "prior"' in info.stdout


def test_a_terminated_training_run_saves_the_step_it_reached(tmp_path):
    import signal
    import subprocess

    out = tmp_path / "pixel.prior"
    command = [
        sys.executable,
        "-m",
        "training",
        "pixel",
        "--size",
        "16",
        "--steps",
        "100000",
        "--save-every",
        "100000",
        "-o",
        str(out),
    ]
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    for line in process.stderr:  # wait until steps are being taken
        if "iteration" in line:
            break
    process.send_signal(signal.SIGTERM)
    _, rest = process.communicate(timeout=60)
    assert process.returncode == 143
    checkpoint = checkpoint_from_bytes(out.read_bytes(), str(out))
    step = checkpoint.manifest.lineage[-1].iterations
    assert 1 <= step < 100000
    assert f"terminated; saved {out} at step {step}; continue it with --resume" in rest


class _Oracle:
    """A prior that knows the answer: its noise prediction points exactly at one image."""

    space, image_size, guidance_scale, sample_guidance_scale = "pixel", 8, 3.0, 3.0
    coarse_guidance_scale = beside_guidance_scale = 3.0
    camera_aware = image_conditioned = False

    def __init__(self, target):
        from m3d.priors.schedule import NoiseSchedule

        self.target, self.schedule = target, NoiseSchedule.linear(1000)

    def encode_prompts(self, prompts, negative):
        from m3d.priors.protocol import PromptEmbedding

        return PromptEmbedding(torch.zeros(len(prompts), 1), torch.zeros(len(negative), 1))

    def encode_references(self, images):
        raise ValueError("no image conditioning")

    def encode_images(self, images):
        return images * 2 - 1

    def predict_noise(self, noisy, t, embedding, camera=None, reference=None):
        abar = self.schedule.alphas_cumprod[t].view(-1, 1, 1, 1)
        return (noisy - abar.sqrt() * self.target) / (1 - abar).sqrt()

    def modules(self):
        return {}


def test_ddim_sampling_reaches_the_image_an_exact_denoiser_points_to():
    from m3d.priors.sample import sample

    target = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(0)) * 2 - 1
    images = sample(_Oracle(target), ["x", "y"], torch.Generator().manual_seed(1), steps=20)
    assert torch.allclose(images * 2 - 1, target.expand(2, -1, -1, -1), atol=1e-5)


def test_prior_commands_describe_and_sample_a_prior_file(tmp_path, m3d):
    from m3d.formats.images import read_image

    run = train(_fresh(TrainConfig(steps=1, scenes=1, views=2)))
    path = tmp_path / "tiny.prior"
    path.write_bytes(checkpoint_to_bytes(run.checkpoint()))
    info = m3d("prior", "info", "--prior", str(path))
    assert info.returncode == 0, info.stderr
    assert b'"resolution": 16' in info.stdout and b'"trained_steps": 1' in info.stdout
    args = [
        "prior",
        "sample",
        "a red cube, front view",
        "--prior",
        str(path),
        "-n",
        "3",
        "--steps",
        "4",
    ]
    assert m3d(*args, "-o", str(tmp_path / "a.png")).returncode == 0
    assert m3d(*args, "-o", str(tmp_path / "b.png")).returncode == 0
    assert read_image(tmp_path / "a.png").shape == (16, 48, 3)
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes(), (
        "same seed, same samples"
    )
    unknown = m3d(
        "prior", "sample", "a red dragon", "--prior", str(path), "-o", str(tmp_path / "c.png")
    )
    assert (
        unknown.returncode == 2
        and "not in the builtin priors' vocabulary" in unknown.stderr.decode()
    )
    assert not (tmp_path / "c.png").exists()


def _train_command(*args):
    from helpers import invoke

    from training.cli import main

    return invoke(["pixel", "--size", "16", *args], group=main)


def test_resuming_a_finished_run_still_writes_the_output(tmp_path):
    first, second = tmp_path / "first.prior", tmp_path / "second.prior"
    done = _train_command("--steps", "2", "--save-every", "2", "-o", str(first))
    assert done.returncode == 0, done.stderr
    again = _train_command("--resume", str(first), "--save-every", "2", "-o", str(second))
    assert again.returncode == 0, again.stderr
    assert b"iteration" not in again.stderr, "nothing was left to train"
    assert (
        checkpoint_from_bytes(second.read_bytes(), str(second)).manifest.lineage[-1].iterations == 2
    )


def test_an_interruption_that_saved_nothing_says_nothing_was_saved(tmp_path, monkeypatch):
    import training.run

    def torn(run, progress=None, **kw):  # the loop's second Ctrl-C: stopped mid-step, no save
        raise KeyboardInterrupt

    monkeypatch.setattr(training.run, "train", torn)
    out = tmp_path / "pixel.prior"
    stopped = _train_command("--steps", "2", "-o", str(out))
    assert stopped.returncode == 130 and not out.exists()
    assert b"saved" not in stopped.stderr and b"--resume" not in stopped.stderr


def test_the_training_seed_is_any_64_bit_integer(tmp_path):
    refused = _train_command("--seed", str(2**64), "-o", str(tmp_path / "x.prior"))
    assert refused.returncode == 2 and b"64-bit integer" in refused.stderr
    assert not (tmp_path / "x.prior").exists()
    size = _train_command("--size", "10", "-o", str(tmp_path / "x.prior"))
    assert (
        size.returncode == 2 and b"--size 10: image_size 10 is not a multiple of 4" in size.stderr
    )


def _with_record(checkpoint, **config):
    """`checkpoint` with its last record's config keys replaced (None: removed)."""
    import dataclasses

    record = checkpoint.manifest.lineage[-1]
    changed = {k: v for k, v in {**record.config, **config}.items() if v is not None}
    manifest = dataclasses.replace(
        checkpoint.manifest, lineage=(dataclasses.replace(record, config=changed),)
    )
    data = checkpoint_to_bytes(dataclasses.replace(checkpoint, manifest=manifest))
    return checkpoint_from_bytes(data, "x.prior")


def test_a_damaged_prior_file_is_refused_naming_the_file_and_what_it_lacks():
    import dataclasses

    import pytest

    from m3d.errors import CheckpointError
    from m3d.stages.config import config_to_dict
    from training.run import from_checkpoint

    run = train(_fresh(TrainConfig(steps=1, scenes=1, views=2)))
    saved = run.checkpoint()
    for key in ("train", "prior"):
        with pytest.raises(CheckpointError, match=f"x.prior: damaged: .* no '{key}' config"):
            from_checkpoint(_with_record(saved, **{key: None}), "x.prior")
    bad = config_to_dict(dataclasses.replace(TINY, heads=3))
    with pytest.raises(CheckpointError, match="x.prior: heads 3 does not divide text_width 32"):
        from_checkpoint(_with_record(saved, prior=bad), "x.prior")
    resumed = from_checkpoint(_with_record(saved, step=None), "x.prior")
    assert resumed.iteration == 1, "the step reached is the record's iterations"


def test_the_object_mix_draws_every_object_equally_often_and_primitives_half_plain():
    from collections import Counter

    from training.pools import _scene_indices

    pool = _training_pool()
    draws = {
        mix: [pool[i] for i in _scene_indices(pool, 4400, generator_for(1, 0), mix)]
        for mix in ("captions", "objects")
    }
    objects = Counter(d.object for d in draws["objects"])
    assert set(objects) == set(OBJECTS)
    assert all(abs(n / 4400 - 1 / len(OBJECTS)) < 0.02 for n in objects.values()), objects
    cubes = [d for d in draws["objects"] if d.object == "cube"]
    assert 0.4 < sum(d.pattern == "plain" for d in cubes) / len(cubes) < 0.6
    composites = sum(
        d.object not in ("cube", "sphere", "cylinder", "cone", "torus") for d in draws["captions"]
    )
    assert composites / 4400 < 0.12, "by caption, composites are rare"
    assert all(split(d) == "train" for d in draws["objects"])


def test_a_fine_tune_starts_from_the_weights_and_lineage_of_its_init_file(tmp_path):
    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.priors.builtin.model import load_builtin_prior

    first, tuned = tmp_path / "first.prior", tmp_path / "tuned.prior"
    assert _train_command("--steps", "2", "-o", str(first)).returncode == 0
    result = _train_command(
        "--init", str(first), "--mix", "objects", "--steps", "1", "-o", str(tuned)
    )
    assert result.returncode == 0, result.stderr.decode()
    start_file, end_file = read_checkpoint_file(first), read_checkpoint_file(tuned)
    lineage = end_file.manifest.lineage
    assert len(lineage) == 2 and lineage[0] == start_file.manifest.lineage[0]
    assert lineage[1].config["train"]["mix"] == "objects" and lineage[1].iterations == 1
    # One step away from the init weights: close to them, not a fresh initialisation.
    before, after = load_builtin_prior(start_file, "a"), load_builtin_prior(end_file, "b")
    for (name, p), q in zip(
        before.denoiser.named_parameters(), after.denoiser.parameters(), strict=True
    ):
        assert (p - q).abs().max() < 1e-2 * max(1.0, p.abs().max().item()), name
    resumed = _train_command(
        "--resume", str(tuned), "--steps", "2", "-o", str(tuned), "--overwrite"
    )
    assert resumed.returncode == 0, resumed.stderr.decode()
    assert read_checkpoint_file(tuned).manifest.lineage[:1] == lineage[:1]


def test_init_and_mix_are_refused_where_they_do_not_apply(tmp_path):
    from helpers import invoke

    from training.cli import main

    out = str(tmp_path / "x.prior")
    vae = invoke(["vae", "--mix", "objects", "-o", out], group=main)
    assert vae.returncode == 2 and "--mix: only the pixel recipe" in vae.stderr.decode()
    both = _train_command("--resume", out, "--init", out, "-o", out)
    assert both.returncode == 2 and "a resumed run keeps its own" in both.stderr.decode()


def test_a_new_pixel_prior_takes_its_widths_and_a_fine_tune_refuses_them(tmp_path):
    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.priors.builtin.model import load_builtin_prior

    narrow, wide = tmp_path / "narrow.prior", tmp_path / "wide.prior"
    assert _train_command("--steps", "1", "-o", str(narrow)).returncode == 0
    made = _train_command("--widths", "48", "96", "192", "--steps", "1", "-o", str(wide))
    assert made.returncode == 0, made.stderr.decode()
    prior = load_builtin_prior(read_checkpoint_file(wide), "wide")
    assert prior.config.widths == (48, 96, 192)
    count = {
        name: sum(
            p.numel()
            for p in load_builtin_prior(read_checkpoint_file(f), name).denoiser.parameters()
        )
        for name, f in (("narrow", narrow), ("wide", wide))
    }
    assert count["wide"] > 2 * count["narrow"]
    other = str(tmp_path / "other.prior")
    tuned = _train_command("--init", str(wide), "--widths", "8", "16", "32", "-o", other)
    assert tuned.returncode == 2
    assert "--widths: only a new pixel prior" in tuned.stderr.decode()
    odd = _train_command("--widths", "8", "12", "32", "--steps", "1", "-o", other)
    assert odd.returncode == 2 and "--widths (8, 12, 32)" in odd.stderr.decode()
