"""The refine stage: optimising a DMTet surface and its texture, and exact resume."""

from dataclasses import replace

import pytest
import torch
from builders import sphere_dmtet_checkpoint, tiny_latent_prior

from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.manifest import PriorRef
from m3d.stages.config import PRESETS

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
        moved = {k for k in ("sdf", "deformation", "material.encoding") if not torch.equal(
            before[k], after[k])}  # fmt: skip
        assert moved == ({"sdf", "deformation"} if lr else {"material.encoding"}), (lr, moved)


def test_a_resumed_refine_equals_an_uninterrupted_one():
    from m3d.stages.refine import optimize, resume_run, start_run

    prior, dmtet = tiny_latent_prior(), sphere_dmtet_checkpoint()
    straight = start_run(dmtet, "d.m3d", REFINE, 2, PriorRef("test"))
    optimize(straight, prior, lambda e: None)
    first = start_run(dmtet, "d.m3d", REFINE, 2, PriorRef("test"))
    optimize(first, prior, lambda e: None, stop=2)
    data = checkpoint_to_bytes(first.checkpoint(with_optimizer=True))
    resumed = resume_run(checkpoint_from_bytes(data, "x.m3d"), "x.m3d")
    assert resumed.iteration == 2
    optimize(resumed, prior, lambda e: None)
    for name, value in straight.checkpoint().tensors.items():
        assert torch.equal(value, resumed.checkpoint().tensors[name]), name


def test_a_refine_recorded_before_the_score_settings_reads_as_the_sds_it_ran():
    from m3d.errors import CheckpointError
    from m3d.stages.refine import recorded_config, start_run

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
    assert recorded_config(older, "old.m3d").score == "sds"
    assert recorded_config(saved, "new.m3d").score == "ism"
    partial = replace(record, config={**old, "score": "ism"})  # a damaged record, not an old one
    damaged = replace(saved, manifest=replace(saved.manifest, lineage=(*lineage[:-1], partial)))
    with pytest.raises(CheckpointError, match="no key 'interval'"):
        recorded_config(damaged, "x.m3d")
    unknown = replace(record, config={**old, "sharpness": 1})
    broken = replace(saved, manifest=replace(saved.manifest, lineage=(*lineage[:-1], unknown)))
    with pytest.raises(CheckpointError, match="unknown key 'sharpness'"):
        recorded_config(broken, "x.m3d")
