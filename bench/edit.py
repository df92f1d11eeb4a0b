"""Field optimisation with a latent prior on the builtin world: edits, coarse, the fine NeRF.

Suites (`cpu` preset, builtin priors; every stage a timed `m3d` process, scored by `m3d eval`):

- `edits` (the default): texture edits and one geometry edit, each from the coarse field of the
  base prompt (seed 0). The base field goes through `m3d refine` and `m3d export` to the base
  .glb; the edit through `m3d edit BASE --prompt NEW`, `m3d refine` and `m3d export` to the
  edited .glb (the stages of `m3d edit | m3d refine | m3d export`, one file each, to time
  them). Scores: the edited .glb against the new caption (IoU, colour error), against the base
  .glb (`m3d eval --against`: voxel IoU of the two surfaces in one frame) and the base .glb
  against its own caption. Goals: the colour under 8.1 in 4 of 5 texture edits; IoU with the
  base mesh >= 0.8 in every texture edit; the edited mesh's IoU against its caption at most
  0.05 below the base mesh's against its own; the geometry edit closer to the cylinder than to
  the cube; `m3d edit` at most 3 minutes, base field to edited .glb at most 8.
- `colours`: colour-only edits in the default mode (blue → red sphere, white → purple cube
  from the white cube's seed-1 field, green → yellow cylinder, red → blue cube) and one shape
  edit (a red cube → a red sphere), as in `edits`. Goals: every colour-only edit keeps its
  base's structure (IoU with the base .glb >= 0.85) and takes its colour (under 8.1); the
  shape edit's IoU against a sphere >= 0.7; an edit that collapses is a failure, not a mesh.
- `latent-coarse`: `m3d coarse "a green cylinder" --prior builtin:latent`, 3 seeds. Goals: mean
  IoU >= 0.6, under 5 minutes a run.
- `fine-nerf`: the fine NeRF (`m3d refine --as field`) against the DMTet fine stage (`m3d
  refine`) from the same coarse field (seed 0), on five plain and three patterned prompts: IoU,
  colour error, pattern score and time side by side.

`--jobs 2` runs two chains at a time, each with one thread (OMP_NUM_THREADS=1), so a time is
that of a run sharing the machine. `--keep DIR` keeps every file and reuses coarse fields (and
base meshes) found there.

    .venv/bin/python bench/edit.py [--suite edits|colours|latent-coarse|fine-nerf] [--jobs 2]
        [--keep DIR] [--only NEW_PROMPT] [-- EDIT ARGS]
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import COLOR_WORDS_APART, M3D, emit  # noqa: E402
from common import m3d_eval as scores  # noqa: E402

TEXTURE_EDITS = [
    ("a red cube", "a blue cube"),
    ("a white sphere", "a green sphere"),
    ("a yellow cylinder", "a purple cylinder"),
    ("a mushroom", "a mushroom with a blue cap"),
    ("a house", "a house with a blue roof"),
]
GEOMETRY_EDITS = [("a red cube", "a red cylinder")]
COLOUR_EDITS = [  # (base, its seed, new)
    ("a blue sphere", 0, "a red sphere"),
    ("a white cube", 1, "a purple cube"),
    ("a green cylinder", 0, "a yellow cylinder"),
    ("a red cube", 0, "a blue cube"),
]
SHAPE_EDIT = ("a red cube", 0, "a red sphere")
KEPT_COLOUR_EDIT = 0.85  # IoU with the base mesh a colour-only edit keeps
SPHERE_IOU = 0.7
LATENT_COARSE = "a green cylinder"
FINE_NERF = [
    "a red cube",
    "a white sphere",
    "a yellow cylinder",
    "a yellow cone",
    "a purple torus",
    "a red cube with white stripes",
    "a blue sphere with yellow dots",
    "a green cylinder with white checks",
]
KEPT = 0.8  # IoU with the base mesh a texture edit keeps
IOU_SLACK = 0.05


def slug(prompt: str) -> str:
    return prompt.replace(" ", "-")


def timed(*args: str) -> float:
    began = time.perf_counter()
    subprocess.run([M3D, "-q", *args], check=True)
    return time.perf_counter() - began


def field(folder: Path, prompt: str, seed: int = 0) -> Path:
    """The coarse field of `prompt` at `seed` (bench/coarse.py's name), made unless it is there."""
    path = folder / f"{slug(prompt)}-{seed}.field.m3d"
    if not path.exists():
        timed("coarse", prompt, "--seed", str(seed), "-o", str(path))
    return path


def base_mesh(folder: Path, prompt: str, seed: int = 0) -> Path:
    """The base field refined and exported, made unless it is there (shared between edits)."""
    source = field(folder, prompt, seed)
    glb = folder / f"{slug(prompt)}-{seed}.glb"
    if not glb.exists():
        mesh = folder / f"{slug(prompt)}-{seed}.mesh.m3d"
        timed("refine", str(source), "-o", str(mesh), "--overwrite")
        timed("export", str(mesh), "-o", str(glb), "--overwrite")
    return glb


def edit_chain(folder: Path, base: str, new: str, edit_args: list[str], seed: int = 0) -> dict:
    source = field(folder, base, seed)
    base_glb = base_mesh(folder, base, seed)
    name = f"{slug(base)}-{seed}-to-{slug(new)}" if seed else f"{slug(base)}-to-{slug(new)}"
    edited, mesh, glb = (folder / f"{name}{s}" for s in (".field.m3d", ".mesh.m3d", ".glb"))
    began = time.perf_counter()
    try:
        edit_s = timed(
            "edit", str(source), "--prompt", new, "-o", str(edited), "--overwrite", *edit_args
        )
    except subprocess.CalledProcessError as failed:  # a collapse is a failure, said so
        run = {"base": base, "seed": seed, "prompt": new, "failed": failed.returncode}
        run["edit_seconds"] = time.perf_counter() - began
        emit(bench="edit_run", **run)
        return run
    seconds = {
        "edit": edit_s,
        "refine": timed("refine", str(edited), "-o", str(mesh), "--overwrite"),
        "export": timed("export", str(mesh), "-o", str(glb), "--overwrite"),
    }
    after, before = scores(glb, new, against=base_glb), scores(base_glb, base)
    run = {
        "base": base,
        "seed": seed,
        "prompt": new,
        "iou": after["iou"],
        "color_error": after["color_error"],
        "roughness": after["roughness"],
        "iou_with_base_mesh": after["iou_against"],
        "base_iou": before["iou"],
        "edit_seconds": seconds["edit"],
        "total_seconds": sum(seconds.values()),
    }
    if (base, new) in GEOMETRY_EDITS or (base, seed, new) == SHAPE_EDIT:
        run["iou_against_base_caption"] = scores(glb, base)["iou"]
        run["base_iou_against_new_caption"] = scores(base_glb, new)["iou"]  # before the edit
    emit(bench="edit_run", **run)
    return run


def edits(folder: Path, jobs: int, only: list[str] | None, edit_args: list[str]) -> None:
    chosen = [(b, n) for b, n in TEXTURE_EDITS + GEOMETRY_EDITS if not only or n in only]
    with ThreadPoolExecutor(jobs) as pool:  # base fields and meshes first: edits share them
        list(pool.map(lambda base: base_mesh(folder, base), dict.fromkeys(b for b, _ in chosen)))
        runs = list(pool.map(lambda pair: edit_chain(folder, *pair, edit_args), chosen))
    done = [r for r in runs if "failed" not in r]
    texture = [r for r in done if (r["base"], r["prompt"]) in TEXTURE_EDITS]
    geometry = [r for r in done if (r["base"], r["prompt"]) in GEOMETRY_EDITS]
    emit(
        bench="edit_summary",
        texture_edits=len(texture),
        colour_right=sum(
            r["color_error"] is not None and r["color_error"] < COLOR_WORDS_APART for r in texture
        ),
        min_iou_with_base_mesh=min((r["iou_with_base_mesh"] for r in texture), default=None),
        structure_kept=sum(r["iou_with_base_mesh"] >= KEPT for r in texture),
        iou_kept=sum(r["iou"] >= r["base_iou"] - IOU_SLACK for r in texture),
        geometry_closer_to_new=sum(r["iou"] > r["iou_against_base_caption"] for r in geometry),
        geometry_edits=len(geometry),
        failed=[r["prompt"] for r in runs if "failed" in r],
        max_edit_seconds=max(r["edit_seconds"] for r in runs),
        max_total_seconds=max(r["total_seconds"] for r in runs),
        median_edit_seconds=statistics.median(r["edit_seconds"] for r in runs),
    )


def colours(folder: Path, jobs: int, only: list[str] | None, edit_args: list[str]) -> None:
    chosen = [e for e in [*COLOUR_EDITS, SHAPE_EDIT] if not only or e[2] in only]
    with ThreadPoolExecutor(jobs) as pool:  # base fields and meshes first: edits share them
        list(pool.map(lambda b: base_mesh(folder, *b), dict.fromkeys(e[:2] for e in chosen)))
        runs = list(pool.map(lambda e: edit_chain(folder, e[0], e[2], edit_args, e[1]), chosen))
    done = [r for r in runs if "failed" not in r]
    colour = [r for r in done if (r["base"], r["seed"], r["prompt"]) != SHAPE_EDIT]
    shape = [r for r in done if (r["base"], r["seed"], r["prompt"]) == SHAPE_EDIT]
    emit(
        bench="edit_colours_summary",
        edits=len(runs),
        failed=[r["prompt"] for r in runs if "failed" in r],
        min_iou_with_base_mesh=min((r["iou_with_base_mesh"] for r in colour), default=None),
        structure_kept=sum(r["iou_with_base_mesh"] >= KEPT_COLOUR_EDIT for r in colour),
        colour_right=sum(
            r["color_error"] is not None and r["color_error"] < COLOR_WORDS_APART for r in colour
        ),
        shape_iou=[r["iou"] for r in shape],
        shape_at_0_7=sum(r["iou"] >= SPHERE_IOU for r in shape),
        max_edit_seconds=max((r["edit_seconds"] for r in runs), default=None),
    )


def latent_coarse(folder: Path, jobs: int, seeds: int) -> None:
    def one(seed: int) -> dict:
        path = folder / f"{slug(LATENT_COARSE)}-{seed}-latent.field.m3d"
        seconds = timed(
            "coarse",
            LATENT_COARSE,
            "--seed",
            str(seed),
            "--prior",
            "builtin:latent",
            "-o",
            str(path),
            "--overwrite",
        )
        run = {
            "prompt": LATENT_COARSE,
            "seed": seed,
            "seconds": seconds,
            "iou": scores(path, LATENT_COARSE)["iou"],
        }
        emit(bench="latent_coarse_run", **run)
        return run

    with ThreadPoolExecutor(jobs) as pool:
        runs = list(pool.map(one, range(seeds)))
    emit(
        bench="latent_coarse_summary",
        runs=len(runs),
        mean_iou=statistics.mean(r["iou"] for r in runs),
        max_seconds=max(r["seconds"] for r in runs),
    )


def fine_nerf(folder: Path, jobs: int, only: list[str] | None) -> None:
    def one(prompt: str) -> dict:
        source = field(folder, prompt)
        nerf, mesh = folder / f"{slug(prompt)}-0.nerf.m3d", folder / f"{slug(prompt)}-0.mesh.m3d"
        run = {"prompt": prompt, "coarse": _keys(scores(source, prompt))}
        run["nerf_seconds"] = timed(
            "refine", str(source), "--as", "field", "-o", str(nerf), "--overwrite"
        )
        run["dmtet_seconds"] = timed("refine", str(source), "-o", str(mesh), "--overwrite")
        run["nerf"], run["dmtet"] = _keys(scores(nerf, prompt)), _keys(scores(mesh, prompt))
        emit(bench="fine_nerf_run", **run)
        return run

    with ThreadPoolExecutor(jobs) as pool:
        runs = list(pool.map(one, [p for p in FINE_NERF if not only or p in only]))
    summary = {"bench": "fine_nerf_summary", "runs": len(runs)}
    for fine in ("coarse", "nerf", "dmtet"):
        for key in ("iou", "color_error", "pattern_score"):
            values = [r[fine][key] for r in runs if r[fine][key] is not None]
            summary[f"{fine}_{key}"] = statistics.mean(values) if values else None
    for fine in ("nerf", "dmtet"):
        summary[f"{fine}_median_seconds"] = statistics.median(r[f"{fine}_seconds"] for r in runs)
    emit(**summary)


def _keys(report: dict) -> dict:
    return {k: report[k] for k in ("iou", "color_error", "pattern_score")}


def main() -> None:
    parser = argparse.ArgumentParser()
    suites = ["edits", "colours", "latent-coarse", "fine-nerf"]
    parser.add_argument("--suite", choices=suites, default="edits")
    parser.add_argument("--jobs", type=int, default=1, help="Chains at a time (one thread each).")
    parser.add_argument("--seeds", type=int, default=3, help="latent-coarse: seeds.")
    parser.add_argument("--only", action="append", default=None, help="Just this (new) prompt.")
    parser.add_argument("--keep", default=None, help="Folder for the checkpoints and meshes.")
    parser.add_argument("edit_args", nargs="*", help="Extra `m3d edit` options (after --).")
    args = parser.parse_args()
    if args.jobs > 1:  # each chain one thread, as bench/coarse.py runs its jobs
        os.environ["OMP_NUM_THREADS"] = "1"
    folder = Path(args.keep or tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    if args.suite == "edits":
        edits(folder, args.jobs, args.only, args.edit_args)
    elif args.suite == "colours":
        colours(folder, args.jobs, args.only, args.edit_args)
    elif args.suite == "latent-coarse":
        latent_coarse(folder, args.jobs, args.seeds)
    else:
        fine_nerf(folder, args.jobs, args.only)


if __name__ == "__main__":
    main()
