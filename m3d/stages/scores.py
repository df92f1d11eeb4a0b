"""`m3d eval`'s scores: a mesh file or checkpoint compared with the ground truth of a
builtin-world caption (m3d.world.evaluate), or with another mesh (`iou_against`).

A field checkpoint is scored by its density isosurface, a dmtet checkpoint by its mesh (both
coloured by their albedo fields, m3d.stages.surfaces, decimated for quick scoring); a mesh file
by its triangles and vertex colours, in m3d's world frame.
"""

import math
from dataclasses import asdict
from pathlib import Path

import torch

from m3d.errors import InputError, NotACheckpointError
from m3d.formats.checkpoint import Checkpoint, read_checkpoint_file
from m3d.formats.meshes import MESH_SUFFIXES, read_mesh
from m3d.geometry.cleanup import quadric_decimation
from m3d.geometry.mesh import Mesh
from m3d.stages.config import EvalConfig
from m3d.stages.lineage import check_checkpoint
from m3d.stages.surfaces import checkpoint_surface
from m3d.world.captions import parse
from m3d.world.evaluate import evaluate, mesh_iou


def report(
    mesh: Mesh, source: str, prompt: str | None, against: str | None, cfg: EvalConfig, seed=0
) -> dict:
    """The JSON report of `m3d eval` on `mesh` (read from `source`): the scores against the
    caption `prompt` (None: none), and `iou_against` the mesh file or checkpoint at `against`;
    a score that cannot be computed is None."""
    scores = {}
    if prompt is not None:
        graded = evaluate(
            mesh, parse(prompt), resolution=cfg.resolution, samples=cfg.samples, seed=seed
        )
        scores = asdict(graded)
    if against is not None:
        scores["iou_against"] = mesh_iou(mesh, file_surface(against), cfg.resolution)
    finite = {  # NaN and infinity are not JSON
        k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in scores.items()
    }
    shown = {"against": against} if against is not None else {}
    return {
        "input": source,
        "prompt": prompt,
        **shown,
        "resolution": cfg.resolution,
        "samples": cfg.samples,
        **finite,
    }


def check_request(prompt: str | None, against: str | None) -> None:
    """What `m3d eval` must be given: a caption, another mesh, or both (and a caption the
    builtin world has)."""
    if prompt is None and against is None:
        raise InputError("give --prompt CAPTION (the ground truth), --against PATH, or both")
    if against == "-":
        raise InputError("--against: give the path of a mesh file or checkpoint, not stdin")
    if prompt is not None:
        parse(prompt)


def file_surface(path: str) -> Mesh:
    """What `m3d eval` scores in the file at `path`: a mesh file's triangles and vertex colours
    (by its extension), or else a checkpoint's (`scored_surface`); a file that is neither gets
    the checkpoint reader's message."""
    if Path(path).suffix.lower() in MESH_SUFFIXES:
        data = read_mesh(path)
        colors = data.vertex_colors
        return Mesh(
            torch.from_numpy(data.vertices),
            torch.from_numpy(data.faces),
            None if colors is None else torch.from_numpy(colors),
        )
    try:
        checkpoint = read_checkpoint_file(path)
    except NotACheckpointError as error:
        raise NotACheckpointError(
            f"{error}; it is not a mesh file m3d reads either (use {', '.join(MESH_SUFFIXES)})"
        ) from None
    return scored_surface(checkpoint, path)


def scored_surface(checkpoint: Checkpoint, source: str) -> Mesh:
    """What `m3d eval` scores of a field or dmtet checkpoint: its surface (`checkpoint_surface`),
    decimated by `scored_mesh`; its lineage's configs are checked first."""
    if checkpoint.kind not in ("field", "dmtet"):
        raise InputError(
            f"{source}: is a {checkpoint.kind} checkpoint; m3d eval scores field and dmtet "
            "checkpoints and mesh files"
        )
    check_checkpoint(checkpoint, source)
    return scored_mesh(checkpoint_surface(checkpoint, source))


def scored_mesh(surface: Mesh, faces_max: int = 20000) -> Mesh:
    """What m3d eval scores of a checkpoint's surface: at most `faces_max` faces (quadric
    decimation, for quick scoring), one level set."""

    @torch.no_grad()
    def albedo(points: torch.Tensor) -> torch.Tensor:
        return torch.cat([surface.albedo(p.float()) for p in points.split(2**16)]).to(points)

    vertices, faces = surface.vertices.detach(), surface.faces
    if len(faces) > faces_max:
        v, f = quadric_decimation(vertices.numpy(), faces.numpy(), faces_max)
        vertices, faces = torch.from_numpy(v).float(), torch.from_numpy(f).long()
    return Mesh(vertices, faces, None, albedo, single_surface=True)
