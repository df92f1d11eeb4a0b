"""Export: the speed of a 50k-face textured mesh, and what the defaults make of real meshes.

Speed. The target: exporting a 50k-face mesh with a 1024² texture takes at most 30 s on the
2-core CPU. The sources are built here, so the benchmark runs on a fresh clone: a coarse field
whose density is a sphere of radius ~0.5 made bumpy by a random density head and whose colour
varies (random hash-grid features), and its dmtet (extracted at `--grid`, about 60k faces at 64).
Each is exported to .glb by the real command (`m3d export ... --faces 50000`, wall time of the
process, median of `--repeats`), and each step is timed inside one run. The baseline in the same
run is xatlas with its default options on the same 50k-face mesh, against the options of
m3d.geometry.uv (the unwrap is the step that dominates).

Assets (`--assets DIR`). Every `*.mesh.m3d` in DIR (the meshes that `bench/refine.py --keep DIR`
leaves) is exported by the real command with the defaults (`--faces auto`), and the .glb is read
back: faces, vertices, UV charts and the share of the texture they cover, file size and wall
time. The goals: a few thousand faces for a plain primitive, a handful of charts, at least 60%
of the texture covered.

Coarse fields (`--fields DIR`). Every `*.field.m3d` in DIR (the fields that `bench/coarse.py
--keep DIR` leaves) is exported as a batch job with `refine = false` exports it, by the real
command with the defaults, to .glb, and once more unbounded (`--faces 0 --no-texture`, to .ply);
both are scored by `m3d eval` against the field's prompt. The goals: at most 20,000 faces for
every plain primitive, the Chamfer distance within 5% of the unbounded surface's.

USD (`--usd MESH`). The checkpoint MESH (the demo cube: `m3d coarse "a red cube" --seed 0 |
m3d refine`) is exported by the real command to .glb and .usdz, in turn, `--repeats` times
(and once to .usdc and .usda): the median wall time of each process and the size of what it writes
(the main file and its texture), both as ratios to the .glb's (the goals for .usdz: within
1.5x the time, within 1.2x the size), the exporters' own time in one process (the file's
bytes from the mesh the stage makes, median of 5), and the errors, failed checks and warnings
of UsdUtils.ComplianceChecker (with ARKit's rules for .usdz).

    .venv/bin/python bench/export.py [--grid 64] [--repeats 3]
    .venv/bin/python bench/export.py --assets DIR
    .venv/bin/python bench/export.py --fields DIR
    .venv/bin/python bench/export.py --usd cube.mesh.m3d [--repeats 5]
"""

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

from m3d.formats.checkpoint import checkpoint_to_bytes  # noqa: E402

M3D = Path(sys.executable).parent / "m3d"


def bumpy_field():
    from dataclasses import replace

    from m3d.formats.manifest import PriorRef
    from m3d.stages.coarse import start_run
    from m3d.stages.config import PRESETS

    cfg = replace(PRESETS["cpu"].coarse, iters=1, batch=1)
    run = start_run("a red sphere", cfg, seed=0, prior_ref=PriorRef("bench"))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        head = run.geometry.density_albedo.out
        head.weight.copy_(torch.randn(head.weight.shape, generator=g) * 0.3)
        head.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 0.0]))
        table = run.geometry.encoding.table
        table.copy_(torch.randn(table.shape, generator=g) * 0.5)
    return run.checkpoint(with_optimizer=False)


def command_seconds(args: list[str], repeats: int) -> tuple[float, str]:
    times, stderr = [], ""
    for _ in range(repeats):
        start = time.perf_counter()
        out = subprocess.run([str(M3D), *args, "--overwrite"], capture_output=True, text=True)
        times.append(time.perf_counter() - start)
        if out.returncode != 0:
            raise SystemExit(out.stderr)
        stderr = out.stderr
    return float(np.median(times)), stderr.strip().splitlines()[-1]


def step_seconds(checkpoint, source: str) -> dict:
    from m3d.stages.export import STEPS, ExportConfig, export

    marks, began = {}, time.perf_counter()
    mesh = export(
        checkpoint,
        source,
        ExportConfig(faces=50000),
        lambda e: marks.setdefault(STEPS[e.step - 1], time.perf_counter() - began),
    )
    steps, last = {}, 0.0
    for name in STEPS:
        steps[name], last = round(marks[name] - last, 2), marks[name]
    return {"faces": len(mesh.faces), "steps_s": steps}


def unwrap_baseline(checkpoint, source: str) -> dict:
    import xatlas

    from m3d.geometry.cleanup import clean, decimate
    from m3d.geometry.uv import coverage, unwrap
    from m3d.stages.export import source_surface

    surface = source_surface(checkpoint, source, 128)
    vertices, faces = decimate(*clean(surface.vertices, surface.faces), 50000)
    start = time.perf_counter()
    ours = unwrap(vertices, faces, 1024)
    ours_s = time.perf_counter() - start
    start = time.perf_counter()
    atlas = xatlas.Atlas()
    atlas.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    packing = xatlas.PackOptions()
    packing.resolution, packing.padding, packing.bilinear = 1024, 2, True
    atlas.generate(xatlas.ChartOptions(), packing)
    default_s = time.perf_counter() - start
    return {
        "faces": len(faces),
        "m3d_s": round(ours_s, 2),
        "m3d_coverage": round(ours.utilization, 3),
        "xatlas_default_s": round(default_s, 2),
        "xatlas_default_coverage": round(coverage(atlas[0][2], atlas[0][1]), 3),
        "speedup": round(default_s / ours_s, 1),
    }


def assets(folder: Path) -> None:
    from m3d.formats.meshes import read_mesh
    from m3d.geometry.uv import chart_count, coverage

    rows = []
    with tempfile.TemporaryDirectory() as out:
        for path in sorted(folder.glob("*.mesh.m3d")):
            glb = Path(out) / "a.glb"
            seconds, _ = command_seconds(["export", str(path), "-o", str(glb)], 1)
            mesh = read_mesh(glb)
            row = {
                "mesh": path.name,
                "faces": len(mesh.faces),
                "vertices": len(mesh.vertices),
                "charts": chart_count(mesh.faces),
                "coverage": round(coverage(mesh.uv, mesh.faces), 3),
                "bytes": glb.stat().st_size,
                "wall_s": round(seconds, 1),
            }
            emit(bench="export_asset", **row)
            rows.append(row)
    if rows:
        emit(
            bench="export_assets_summary",
            meshes=len(rows),
            **{
                f"median_{k}": statistics.median(r[k] for r in rows)
                for k in ("faces", "charts", "coverage", "bytes", "wall_s")
            },
            min_coverage=min(r["coverage"] for r in rows),
            covering_60_percent=sum(r["coverage"] >= 0.6 for r in rows),
        )


def fields(folder: Path) -> None:
    """Every `*.field.m3d` in `folder` exported as a batch job with `refine = false` exports
    it: the defaults (`--faces auto`) to .glb, and the unbounded surface (`--faces 0
    --no-texture`, nothing to unwrap) to .ply; both scored against the field's prompt."""
    from common import m3d_eval

    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.formats.meshes import read_mesh

    rows = []
    with tempfile.TemporaryDirectory() as out:
        glb, ply = Path(out) / "a.glb", Path(out) / "full.ply"
        for path in sorted(folder.glob("*.field.m3d")):
            prompt = read_checkpoint_file(path).manifest.prompt
            seconds, _ = command_seconds(["export", str(path), "-o", str(glb)], 1)
            full_s, _ = command_seconds(
                ["export", str(path), "-o", str(ply), "--faces", "0", "--no-texture"], 1
            )
            bounded, unbounded = m3d_eval(glb, prompt), m3d_eval(ply, prompt)
            row = {
                "field": path.name,
                "faces": len(read_mesh(glb).faces),
                "unbounded_faces": len(read_mesh(ply).faces),
                "bytes": glb.stat().st_size,
                "wall_s": round(seconds, 1),
                "chamfer": bounded["chamfer"],
                "unbounded_chamfer": unbounded["chamfer"],
                "chamfer_ratio": round(bounded["chamfer"] / unbounded["chamfer"], 4),
                "iou": bounded["iou"],
                "roughness": bounded["roughness"],
            }
            emit(bench="export_field", **row)
            rows.append(row)
    if rows:
        emit(
            bench="export_fields_summary",
            fields=len(rows),
            max_faces=max(r["faces"] for r in rows),
            max_bytes=max(r["bytes"] for r in rows),
            max_chamfer_ratio=max(r["chamfer_ratio"] for r in rows),
            median_wall_s=statistics.median(r["wall_s"] for r in rows),
        )


def usd(mesh: Path, repeats: int) -> None:
    suffixes = (".glb", ".usdz", ".usdc", ".usda")
    times: dict[str, list[float]] = {s: [] for s in suffixes}
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder)
        for run in range(repeats):  # the formats in turn, so that load on the machine hits all
            for suffix in suffixes if run == 0 else suffixes[:2]:  # .usdc and .usda: once
                seconds, _ = command_seconds(["export", str(mesh), "-o", f"{out}/a{suffix}"], 1)
                times[suffix].append(seconds)
        glb_s = statistics.median(times[".glb"])
        glb_bytes = written_bytes(out, ".glb")
        writers = writer_seconds(mesh, suffixes)
        for suffix in suffixes:
            median_s, size = statistics.median(times[suffix]), written_bytes(out, suffix)
            row = {
                "mesh": mesh.name,
                "format": suffix,
                "bytes": size,
                "median_s": round(median_s, 2),
            }
            row["runs_s"] = [round(t, 2) for t in times[suffix]]
            row["writer_s"] = round(writers[suffix], 3)
            if suffix != ".glb":
                row |= compliance(out / f"a{suffix}")
                row["bytes_vs_glb"] = round(size / glb_bytes, 3)
                row["time_vs_glb"] = round(median_s / glb_s, 3)
                row["writer_vs_glb"] = round(writers[suffix] / writers[".glb"], 2)
            emit(bench="export_usd", **row)


def writer_seconds(mesh: Path, suffixes) -> dict[str, float]:
    """The exporters' own time in one process (median of 5, after a first call that imports
    usd-core), on the mesh the export stage makes of `mesh` with the defaults."""
    from common import median_seconds

    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.formats.mesh_export import EXPORTERS, Asset
    from m3d.stages.export import ExportConfig, export

    surface = export(read_checkpoint_file(mesh), str(mesh), ExportConfig())
    asset = Asset(name="a-red-cube", prompt="a red cube")
    return {s: median_seconds(lambda s=s: EXPORTERS[s](surface, "a", asset)) for s in suffixes}


def written_bytes(folder: Path, suffix: str) -> int:
    """The size of what `m3d export -o a{suffix}` wrote: the file and its texture beside it."""
    files = [folder / f"a{suffix}", *folder.glob(f"a_{suffix[1:]}_albedo.*")]
    return sum(p.stat().st_size for p in files)


def compliance(path: Path) -> dict:
    """What UsdUtils.ComplianceChecker reports (ARKit's rules too for .usdz), counted."""
    import warnings

    with warnings.catch_warnings():  # deprecated in favour of the validation framework
        warnings.simplefilter("ignore", DeprecationWarning)
        from pxr.UsdUtils.complianceChecker import ComplianceChecker

        checker = ComplianceChecker(arkit=path.suffix == ".usdz")
        checker.CheckCompliance(str(path))
    return {
        "compliance_errors": len(checker.GetErrors()),
        "compliance_failed_checks": len(checker.GetFailedChecks()),
        "compliance_warnings": len(checker.GetWarnings()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--assets", type=Path, default=None, help="Folder of *.mesh.m3d files.")
    parser.add_argument("--usd", type=Path, default=None, help="A mesh checkpoint to export.")
    parser.add_argument("--fields", type=Path, default=None, help="Folder of *.field.m3d files.")
    args = parser.parse_args()
    if args.fields is not None:
        fields(args.fields)
        return
    if args.usd is not None:
        usd(args.usd, args.repeats)
        return
    if args.assets is not None:
        assets(args.assets)
        return
    from m3d.stages import extract
    from m3d.stages.config import ExtractConfig

    field = bumpy_field()
    dmtet = extract.run(field, source="field", cfg=ExtractConfig(grid=args.grid))
    with tempfile.TemporaryDirectory() as folder:
        for name, checkpoint in (("dmtet", dmtet), ("field", field)):
            path = Path(folder) / f"{name}.m3d"
            path.write_bytes(checkpoint_to_bytes(checkpoint))
            glb = str(Path(folder) / f"{name}.glb")
            seconds, summary = command_seconds(
                ["export", str(path), "-o", glb, "--faces", "50000", "--texture-size", "1024"],
                args.repeats,
            )
            emit(
                bench="export",
                source=name,
                wall_s=round(seconds, 2),
                summary=summary,
                target_s=30,
                **step_seconds(checkpoint, str(path)),
            )
        emit(bench="export_unwrap", source="field", **unwrap_baseline(field, "field"))


if __name__ == "__main__":
    main()
