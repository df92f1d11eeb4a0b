"""Exported files as Blender and three.js show them: upright, facing front, on the ground, coloured.

    .venv/bin/python tests/viewers/check.py [--keep DIR]

Writes a figure that tells up, front and right apart (tests/builders.py `figure_mesh`: a tall
box with a nose at its front and an ear on its right, red in front and blue behind) in every
format m3d exports: .glb, .gltf
(with .bin and .png), .obj (with .mtl and .png), a vertex-coloured .glb and .ply, and .usdz
(when usd-core is installed). Then:

- Blender (`blender` on PATH; Debian's package), headless, its default importers
  (tests/viewers/blender_import.py): each file must stand on z = 0, 1.0 tall, its nose towards
  -Y (what Blender's front view looks at) and its ear towards +X (no mirror), with a
  non-metallic material whose base colour comes from the texture or the colour attribute (PLY:
  a colour attribute and no material); not the .usdz (Debian's Blender is built without USD);
- three.js in headless Chromium (`chromium` on PATH; `npm ci` in tests/viewers), its glTF, OBJ
  (with MTL), PLY and USD loaders (tests/viewers/view.html; the PLY turned from +Z up to +Y up, as
  docs/export.md tells three.js users to): each must stand on y = 0, its nose towards +Z
  (three.js's front) and its ear towards +X, with its colour map or vertex colours, the middle
  pixel red seen from the front and blue from the back.

Prints one line per file and viewer and exits 1 if any check fails. tests/test_viewers.py runs
it (marked slow, skipped where a viewer is missing).
"""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent))
from builders import figure_albedo, figure_mesh  # noqa: E402

FILES = ("fig.glb", "fig.gltf", "fig.obj", "colours.glb", "colours.ply")
USD_FILES = ("fig.usdz",)  # three.js only


def usd_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("pxr") is not None


def write_figures(folder: Path) -> list[str]:
    """The figure in every format, as `m3d export` writes them (PLY and --vertex-colors: colours
    sampled at the vertices)."""
    import torch

    from m3d.formats.mesh_export import EXPORTERS, Asset

    textured = figure_mesh()
    colours = figure_albedo(torch.from_numpy(textured.vertices)).numpy()
    coloured = replace(textured, uv=None, texture=None, vertex_colors=colours)
    names = FILES + (USD_FILES if usd_installed() else ())
    for name in names:
        mesh = coloured if name.startswith("colours") else textured
        stem, suffix = name.split(".")
        for file, data in EXPORTERS["." + suffix](mesh, stem, Asset(name="figure")).items():
            (folder / file).write_bytes(data)
    return list(names)


def reports(command: list[str]) -> list[dict]:
    out = subprocess.run(command, capture_output=True, text=True, timeout=600)
    lines = [json.loads(line[4:]) for line in out.stdout.splitlines() if line.startswith("M3D ")]
    if out.returncode != 0 or not lines:
        raise RuntimeError(f"{command[0]} failed: {out.stderr[-2000:]}")
    return lines


def pose_problems(report: dict, up: int, front: str) -> list[str]:
    """Whether the figure stands 1.0 tall on the ground along axis `up`, facing `front` with
    its ear on +X (the viewer's right)."""
    problems = []
    low, high, axis = report["low"][up], report["high"][up], "xyz"[up]
    if abs(low) > 1e-3 or abs(high - 1.0) > 1e-3:
        problems.append(f"not standing 1.0 tall on {axis} = 0: {axis} {low}..{high}")
    if report["nose"] != front or report["ear"] != "+X":
        problems.append(
            f"faces {report['nose']} with its right {report['ear']}, not {front} and +X"
        )
    return problems


def blender_problems(report: dict) -> list[str]:
    problems = pose_problems(report, 2, "-Y")
    if report["file"].endswith(".ply"):
        if not report["color_attributes"]:
            problems.append("no colour attribute")
    elif report["metallic"] != 0.0 or report["source"] not in ("image", "attribute"):
        problems.append(
            f"material: base colour from {report['source']}, metallic {report['metallic']}"
        )
    return problems


def three_problems(report: dict) -> list[str]:
    if "error" in report:
        return [report["error"][:200]]
    problems = pose_problems(report, 1, "+Z")
    if not (report["map"] or report["vertexColors"]):
        problems.append("neither a colour map nor vertex colours")
    if report["metalness"] not in (0, None):
        problems.append(f"metalness {report['metalness']}")
    red, blue = report["front"], report["back"]
    if not (red[0] > 150 and red[2] < 100 and blue[2] > 150 and blue[0] < 100):
        problems.append(f"front {red} is not red or back {blue} is not blue")
    return problems


def blender(folder: Path, files: list[str]) -> list[dict]:
    script = HERE / "blender_import.py"
    command = ["blender", "-b", "--factory-startup", "--python", str(script), "--"]
    return reports(command + [str(folder / f) for f in files])


def three(folder: Path, files: list[str]) -> list[dict]:
    return reports(["node", str(HERE / "threejs_view.mjs"), str(folder), *files])


def available() -> dict[str, bool]:
    return {
        "blender": shutil.which("blender") is not None,
        "three.js": shutil.which("chromium") is not None
        and (HERE / "node_modules" / "three").is_dir(),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, default=None, help="Folder for the files.")
    args = parser.parse_args()
    folder = args.keep or Path(tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    files = write_figures(folder)
    failed = False
    for viewer, run, judge in (
        ("blender", blender, blender_problems),
        ("three.js", three, three_problems),
    ):
        if not available()[viewer]:
            print(f"{viewer}: not installed, skipped")
            continue
        shown = [f for f in files if viewer == "three.js" or f not in USD_FILES]
        for report in run(folder, shown):
            problems = judge(report)
            failed |= bool(problems)
            verdict = "; ".join(problems) or "ok"
            print(f"{viewer:8s} {report['file']:12s} {verdict}  {json.dumps(report)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
