"""The refine stage: optimising a DMTet surface and its texture, and exact resume."""

from dataclasses import replace

import pytest
import torch
from builders import loaded, sphere_dmtet_checkpoint, tiny_latent_prior

from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.manifest import PriorRef
from m3d.stages import refine, runner
from m3d.stages.config import PRESETS, RefineConfig
from m3d.stages.request import Given, recorded_config
from m3d.stages.runner import Saving

REFINE = replace(PRESETS["cpu"].refine, iters=4, batch=1, resolution=32)


def test_refine_iterations_change_the_mesh_and_texture_and_record_their_run():
    from m3d.stages.refine import optimize, start_run

    prior, dmtet = tiny_latent_prior(), sphere_dmtet_checkpoint()
    run = start_run(dmtet, "d.m3d", REFINE, 1, PriorRef("test"), prompt="a blue sphere")
    before = {k: v.clone() for k, v in run.checkpoint().tensors.items()}
    events = []
    optimize(run, prior, events.append)
    assert [e.step for e in events] == [1, 2, 3, 4]
    after = checkpoint_from_bytes(checkpoint_to_bytes(run.checkpoint()), "r.m3d")
    for name in ("sdf", "deformation", "material.encoding", "material.albedo.out.weight"):
        assert not torch.equal(before[name], after.tensors[name]), name
    assert torch.equal(before["background.out.weight"], after.tensors["background.out.weight"])
    assert after.manifest.prompt == "a blue sphere" and after.manifest.kind == "dmtet"
    assert [r.stage for r in after.manifest.lineage] == ["coarse", "extract", "refine"]
    assert after.manifest.lineage[-1].iterations == 4


def test_the_texture_and_the_geometry_learn_at_their_own_rates():
    from m3d.stages.refine import optimize, start_run

    prior, dmtet = tiny_latent_prior(), sphere_dmtet_checkpoint()
    for lr, texture_lr in ((1e-2, 0.0), (0.0, 1e-2)):
        run = start_run(
            dmtet,
            "d.m3d",
            replace(REFINE, lr=lr, texture_lr=texture_lr, textureless_prob=0.0),
            1,
            None,
        )
        before = {k: v.clone() for k, v in run.checkpoint().tensors.items()}
        optimize(run, prior, lambda e: None, stop=2)
        after = run.checkpoint().tensors
        moved = {
            k
            for k in ("sdf", "deformation", "material.encoding")
            if not torch.equal(before[k], after[k])
        }
        assert moved == ({"sdf", "deformation"} if lr else {"material.encoding"}), (lr, moved)


@pytest.mark.parametrize("random_background", [0.0, 1.0])
def test_a_resumed_refine_equals_an_uninterrupted_one(random_background):
    from m3d.stages.refine import optimize, start_run

    prior, dmtet = tiny_latent_prior(), sphere_dmtet_checkpoint()
    cfg = replace(REFINE, random_background=random_background, textureless_prob=0.0)
    straight = start_run(dmtet, "d.m3d", cfg, 2, PriorRef("test"))
    optimize(straight, prior, lambda e: None)
    first = start_run(dmtet, "d.m3d", cfg, 2, PriorRef("test"))
    optimize(first, prior, lambda e: None, stop=2)
    data = checkpoint_to_bytes(first.checkpoint(with_optimizer=True))
    resumed = runner.restored(refine.STAGE, None, checkpoint_from_bytes(data, "x.m3d"), "x.m3d")
    assert resumed.iteration == 2 and resumed.cfg.random_background == random_background
    optimize(resumed, prior, lambda e: None)
    for name, value in straight.checkpoint().tensors.items():
        assert torch.equal(value, resumed.checkpoint().tensors[name]), name


@pytest.mark.parametrize("random_background", [0.0, 1.0])
def test_the_views_a_refine_picks_are_rendered_over_solid_colours(random_background, monkeypatch):
    rendered, real = [], refine.render_surface

    def spy(*args):
        out = real(*args)
        rendered.append((args[-1], out))
        return out

    monkeypatch.setattr(refine, "render_surface", spy)
    cfg = replace(REFINE, random_background=random_background, iters=2, textureless_prob=0.0)
    run = refine.start_run(sphere_dmtet_checkpoint(), "d.m3d", cfg, 0, None)
    refine.optimize(run, tiny_latent_prior(), lambda e: None)
    assert len(rendered) == 2
    for backdrop, out in rendered:
        if not random_background:
            assert backdrop is None
            continue
        assert backdrop.chosen.all()
        outside = out.masks == 0
        for view in range(cfg.batch):
            shown = out.images[view][outside[view]].detach()
            assert torch.allclose(shown, backdrop.colors[view].expand_as(shown))


def test_a_refine_recorded_before_the_score_settings_reads_as_the_sds_it_ran():
    from m3d.errors import CheckpointError
    from m3d.stages.refine import start_run

    run = start_run(sphere_dmtet_checkpoint(), "d.m3d", replace(REFINE, score="ism"), 1, None)
    saved = run.checkpoint(with_optimizer=True)
    record = saved.manifest.lineage[-1]
    old = {
        k: v for k, v in record.config.items() if k not in ("score", "interval", "inversion_steps")
    }
    lineage = (*saved.manifest.lineage[:-1], replace(record, config=old))
    older = checkpoint_from_bytes(
        checkpoint_to_bytes(replace(saved, manifest=replace(saved.manifest, lineage=lineage))),
        "old.m3d",
    )
    assert recorded_config(older, "old.m3d", "refine", RefineConfig).score == "sds"
    assert recorded_config(saved, "new.m3d", "refine", RefineConfig).score == "ism"
    partial = replace(record, config={**old, "score": "ism"})  # a damaged record, not an old one
    damaged = replace(saved, manifest=replace(saved.manifest, lineage=(*lineage[:-1], partial)))
    with pytest.raises(CheckpointError, match="no key 'interval'"):
        recorded_config(damaged, "x.m3d", "refine", RefineConfig)
    unknown = replace(record, config={**old, "sharpness": 1})
    broken = replace(saved, manifest=replace(saved.manifest, lineage=(*lineage[:-1], unknown)))
    with pytest.raises(CheckpointError, match="unknown key 'sharpness'"):
        recorded_config(broken, "x.m3d", "refine", RefineConfig)


def _first_step_gradients(pixel_prior, weight: float) -> dict[str, torch.Tensor]:
    """The gradients of refine's first step on the sphere, the pixel prior at `weight`."""
    from m3d.stages.refine import optimize, start_run

    prior, dmtet = tiny_latent_prior(), sphere_dmtet_checkpoint()
    cfg = replace(REFINE, pixel_weight=weight, iters=1)
    run = start_run(dmtet, "d.m3d", cfg, 1, None, prompt="a blue sphere")
    seen = {}

    def observe(optimizer, args, kwargs):
        seen.update({n: p.grad.clone() for n, p in run.parameters().items() if p.grad is not None})

    run.optimizer.register_step_pre_hook(observe)
    optimize(run, prior, lambda e: None, pixel_prior=pixel_prior if weight else None)
    return seen


def test_a_pixel_prior_adds_its_sds_at_its_weight():
    from builders import tiny_pixel_prior

    pixel = tiny_pixel_prior()
    alone, once, twice = (_first_step_gradients(pixel, w) for w in (0.0, 3.0, 6.0))
    assert set(alone) == set(once) == set(twice)
    moved = 0
    for name in alone:  # linear in the weight: the same pixel-prior gradient added once, twice
        added, scale = once[name] - alone[name], float(twice[name].abs().max())
        torch.testing.assert_close(twice[name] - once[name], added, rtol=0, atol=1e-5 * scale)
        moved += bool(added.abs().max() > 0)
    assert moved >= 2, "the pixel prior's score reaches the surface and the texture"


def test_without_a_pixel_prior_the_run_records_no_pixel_weight_and_a_resume_needs_one():
    from builders import tiny_pixel_prior

    from m3d.errors import InputError

    prior, dmtet = loaded(tiny_latent_prior()), sphere_dmtet_checkpoint()
    given = Given("a blue sphere", config=replace(REFINE, iters=1), prior=prior, input=dmtet)
    plain = refine.run(refine.resolve(given))
    assert plain.manifest.lineage[-1].config["pixel_weight"] == 0.0
    beside = replace(given, pixel_prior=loaded(tiny_pixel_prior(), "tiny.prior"))
    saved = refine.run(refine.resolve(beside), saving=Saving(lambda c: None, 1))
    assert saved.manifest.lineage[-1].config["pixel_prior"] == "tiny.prior"
    assert saved.manifest.lineage[-1].config["pixel_weight"] == REFINE.pixel_weight > 0
    from m3d.priors.builtin.model import BuiltinPixelPrior

    own = BuiltinPixelPrior.beside_guidance_scale  # the pixel prior's own guidance beside
    assert saved.manifest.lineage[-1].config["pixel_guidance_scale"] == own
    assert plain.manifest.lineage[-1].config["pixel_guidance_scale"] is None
    again = checkpoint_from_bytes(checkpoint_to_bytes(saved), "r.m3d")
    resumed = Given(options={"iters": 2}, prior=prior, resume=again, source="r.m3d")
    named = "the prior 'tiny.prior'; m3d does not open a prior because a checkpoint names it"
    with pytest.raises(InputError, match=f"{named}: pass --pixel-prior"):
        refine.resolve(resumed)
    record = saved.manifest.lineage[-1]
    unnamed = replace(record, config={**record.config, "pixel_prior": ""})
    lineage = (*saved.manifest.lineage[:-1], unnamed)
    bare = replace(again, manifest=replace(again.manifest, lineage=lineage))
    scored = r"the run was scored beside the pixel prior \(unnamed\) \(pixel_weight 40\)"
    with pytest.raises(InputError, match=f"--resume r.m3d: {scored}; pass --pixel-prior"):
        refine.resolve(replace(resumed, resume=bare))
    with pytest.raises(InputError, match="--pixel-prior test: a latent prior; give a pixel prior"):
        refine.resolve(replace(given, pixel_prior=loaded(tiny_latent_prior())))
    with pytest.raises(InputError, match="'dragon' not in"):  # the pixel prior encodes it too
        refine.resolve(replace(beside, prompt="a blue dragon"))


def test_a_resumed_refine_beside_a_pixel_prior_equals_an_uninterrupted_one():
    from builders import tiny_pixel_prior

    from m3d.stages.refine import optimize, start_run

    prior, pixel, dmtet = tiny_latent_prior(), tiny_pixel_prior(), sphere_dmtet_checkpoint()
    straight = start_run(dmtet, "d.m3d", REFINE, 2, PriorRef("test"))
    optimize(straight, prior, lambda e: None, pixel_prior=pixel)
    first = start_run(dmtet, "d.m3d", REFINE, 2, PriorRef("test"))
    optimize(first, prior, lambda e: None, stop=2, pixel_prior=pixel)
    data = checkpoint_to_bytes(first.checkpoint(with_optimizer=True))
    resumed = runner.restored(refine.STAGE, None, checkpoint_from_bytes(data, "x.m3d"), "x.m3d")
    optimize(resumed, prior, lambda e: None, pixel_prior=pixel)
    alone = start_run(dmtet, "d.m3d", REFINE, 2, PriorRef("test"))
    optimize(alone, prior, lambda e: None)
    tensors = straight.checkpoint().tensors
    for name, value in tensors.items():
        assert torch.equal(value, resumed.checkpoint().tensors[name]), name
    assert not torch.equal(
        tensors["material.encoding"], alone.checkpoint().tensors["material.encoding"]
    )


def test_a_refine_recorded_before_the_pixel_prior_reads_as_without_one():
    from m3d.stages.refine import start_run

    run = start_run(sphere_dmtet_checkpoint(), "d.m3d", REFINE, 1, None)
    saved = run.checkpoint(with_optimizer=True)
    record = saved.manifest.lineage[-1]
    newer = ("pixel_weight", "pixel_guidance_scale", "pixel_prior")
    old = {k: v for k, v in record.config.items() if k not in newer}  # has the ISM keys
    lineage = (*saved.manifest.lineage[:-1], replace(record, config=old))
    older = replace(saved, manifest=replace(saved.manifest, lineage=lineage))
    assert recorded_config(older, "old.m3d", "refine", RefineConfig).pixel_weight == 0.0
    recorded = recorded_config(saved, "new.m3d", "refine", RefineConfig)
    assert recorded.pixel_weight == REFINE.pixel_weight


def test_a_refine_recorded_before_random_backgrounds_reads_as_over_the_map_alone():
    from m3d.stages.refine import start_run

    saved = start_run(sphere_dmtet_checkpoint(), "d.m3d", REFINE, 1, None).checkpoint()
    record = saved.manifest.lineage[-1]
    old = {k: v for k, v in record.config.items() if k != "random_background"}
    lineage = (*saved.manifest.lineage[:-1], replace(record, config=old))
    older = replace(saved, manifest=replace(saved.manifest, lineage=lineage))
    assert recorded_config(older, "old.m3d", "refine", RefineConfig).random_background == 0.0
    recorded = recorded_config(saved, "new.m3d", "refine", RefineConfig)
    assert recorded.random_background == REFINE.random_background > 0
