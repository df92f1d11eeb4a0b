"""What exported files say as other software reads them: axes, front, ground contact, names,
records, index width, UV charts, and glTF's three packagings (all passing the Khronos validator).

Files are reloaded with plain trimesh (no m3d reader) where the question is what other software
sees, and with m3d's reader where it is what `m3d eval` and `m3d render` see.
"""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from builders import figure_albedo, figure_mesh

from m3d.formats.checkpoint import checkpoint_to_bytes
from m3d.formats.gltf import read_tree
from m3d.formats.mesh_export import EXPORTERS, Asset, ExportMesh, slug
from m3d.formats.meshes import read_mesh
from m3d.stages.config import ExportConfig
from m3d.stages.export import export

VALIDATOR = Path(__file__).parent / "gltf" / "validate.js"


def _validate(path: Path) -> None:
    out = subprocess.run(["node", str(VALIDATOR), str(path)], capture_output=True, timeout=120)
    assert out.returncode == 0, out.stderr.decode()
    issues = json.loads(out.stdout)["issues"]
    assert issues["numErrors"] == issues["numWarnings"] == issues["numHints"] == 0, issues


def _write(files: dict[str, bytes], folder: Path) -> Path:
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder / next(iter(files))


@pytest.fixture(scope="module")
def figure():
    return figure_mesh()


# The file axes that each format should show: (up axis, front direction, right direction).
Y_UP = (1, (0, 0, 1), (1, 0, 0))
AXES = {".glb": Y_UP, ".gltf": Y_UP, ".obj": Y_UP, ".ply": (2, (0, -1, 0), (1, 0, 0))}


def _height_of_side(vertices: np.ndarray, direction, up: int) -> float:
    """How tall the outermost vertices towards `direction` are (the nose: 0.2, the ear: 0.4)."""
    along = vertices @ np.asarray(direction, float)
    return float(np.ptp(vertices[along > along.max() - 1e-4][:, up]))


@pytest.mark.parametrize("suffix", list(AXES))
@pytest.mark.parametrize("origin", ["bottom", "center"])
def test_every_format_stands_upright_faces_front_and_sits_where_asked(
    figure, tmp_path, suffix, origin
):
    path = _write(EXPORTERS[suffix](figure, "fig", Asset(origin=origin)), tmp_path)
    loaded = trimesh.load(path, force="mesh", process=False)
    low, high = loaded.bounds
    up, front, right = AXES[suffix]
    assert high[up] - low[up] == pytest.approx(1.0, abs=1e-5), "the tall side is up"
    horizontal = [a for a in range(3) if a != up]
    assert np.allclose((low + high)[horizontal] / 2, 0, atol=1e-6), "centred horizontally"
    ground = low[up] if origin == "bottom" else (low[up] + high[up]) / 2
    assert ground == pytest.approx(0, abs=1e-6)
    vertices = np.asarray(loaded.vertices)
    assert _height_of_side(vertices, front, up) == pytest.approx(0.2, abs=1e-5), "nose in front"
    assert _height_of_side(vertices, -np.asarray(front), up) == pytest.approx(1.0, abs=1e-5)
    assert _height_of_side(vertices, right, up) == pytest.approx(0.4, abs=1e-5), "ear: no mirror"
    welded = trimesh.Trimesh(vertices, loaded.faces)  # merged by position: closed
    assert welded.volume > 0, "faces wind outwards"
    back_in_world = read_mesh(path)  # m3d reads it back in the world frame, where it was
    assert np.allclose(np.sort(back_in_world.vertices, 0), np.sort(figure.vertices, 0), atol=1e-5)


@pytest.mark.parametrize("suffix", [".glb", ".obj"])
def test_the_front_is_red_in_glb_and_obj_alike(figure, tmp_path, suffix):
    """The texture follows the vertices: the front (+Z in the file) samples red."""
    path = _write(EXPORTERS[suffix](figure, "fig"), tmp_path)
    loaded = read_mesh(path)
    colors = loaded.vertex_colors  # the texture, sampled at the vertices
    front = loaded.vertices[:, 0] > 0.35  # the nose, in the world frame
    assert front.any() and (colors[front, 0] > 0.8).all() and (colors[front, 2] < 0.2).all()


def test_gltf_names_records_and_material(figure, tmp_path):
    asset = Asset(name=slug("A red cube, 2 m!"), prompt="A red cube, 2 m!")
    tree = read_tree(_write(EXPORTERS[".glb"](figure, "x", asset), tmp_path).read_bytes())
    assert asset.name == "a-red-cube-2-m"
    names = [tree[k][0]["name"] for k in ("scenes", "nodes", "meshes", "materials", "images")]
    assert names == [asset.name] * 5
    from m3d import __version__

    extras = tree["asset"]["extras"]
    assert extras["prompt"] == "A red cube, 2 m!" and extras["m3d_version"] == __version__
    assert extras["origin"] == "bottom" and len(extras["world_origin"]) == 3
    pbr = tree["materials"][0]["pbrMetallicRoughness"]
    assert pbr["metallicFactor"] == 0.0 and pbr["roughnessFactor"] == 1.0
    obj = _write(EXPORTERS[".obj"](figure, "x", asset), tmp_path).read_text().splitlines()
    assert f"o {asset.name}" in obj and f"usemtl {asset.name}" in obj
    assert json.loads(obj[0].removeprefix("# m3d "))["prompt"] == "A red cube, 2 m!"
    assert f"newmtl {asset.name}" in (tmp_path / "x.mtl").read_text()


def test_slug_of_an_empty_or_symbolic_prompt_falls_back():
    assert slug("") == "m3d" and slug("!!!") == "m3d" and slug("Ünïcode  cat") == "unicode-cat"


@pytest.mark.parametrize("count", [3, 65535, 65536])
def test_indices_are_16_bit_when_they_fit(tmp_path, count):
    """16 bits up to 65,535 vertices (65535 itself is the primitive-restart value)."""
    g = np.random.default_rng(0)
    vertices = g.normal(size=(count, 3)).astype(np.float32)
    faces = np.stack([np.arange(count - 2), np.arange(1, count - 1), np.arange(2, count)], 1)
    path = _write(EXPORTERS[".glb"](ExportMesh(vertices, faces), "s"), tmp_path)
    tree = read_tree(path.read_bytes())
    indices = tree["accessors"][tree["meshes"][0]["primitives"][0]["indices"]]
    assert indices["componentType"] == (5123 if count <= 65535 else 5125)
    _validate(path)
    assert np.array_equal(trimesh.load(path, force="mesh", process=False).faces, faces)


@pytest.mark.parametrize(
    ("colours", "embed", "files"),
    [
        ("texture", False, ["s.bin", "s.gltf", "s_gltf_albedo.png"]),
        ("texture", True, ["s.gltf"]),
        ("vertex", False, ["s.bin", "s.gltf"]),
        ("none", True, ["s.gltf"]),
    ],
)
def test_gltf_packagings_validate_and_read_back_alike(figure, tmp_path, colours, embed, files):
    if colours == "vertex":
        mesh = _vertex_coloured(figure)
    elif colours == "none":
        mesh = ExportMesh(figure.vertices, figure.faces, normals=figure.normals)
    else:
        mesh = figure
    (tmp_path / "gltf").mkdir()
    path = _write(EXPORTERS[".gltf"](mesh, "s", Asset(embed=embed)), tmp_path / "gltf")
    assert sorted(p.name for p in (tmp_path / "gltf").iterdir()) == files
    _validate(path)
    reference = _write(EXPORTERS[".glb"](mesh, "r"), tmp_path)
    _validate(reference)
    a, b = read_mesh(path), read_mesh(reference)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    for key in ("uv", "texture", "vertex_colors"):
        x, y = getattr(a, key), getattr(b, key)
        assert (x is None) == (y is None) and (x is None or np.array_equal(x, y)), key


def _vertex_coloured(figure: ExportMesh) -> ExportMesh:
    colors = figure_albedo(torch.from_numpy(figure.vertices)).numpy()
    return ExportMesh(figure.vertices, figure.faces, vertex_colors=colors, normals=figure.normals)


def test_a_gltf_whose_name_needs_escaping_reads_back(figure, tmp_path):
    path = _write(EXPORTERS[".gltf"](figure, "my cube #1"), tmp_path)
    tree = json.loads(path.read_text())
    assert tree["buffers"][0]["uri"] == "my%20cube%20%231.bin"  # a URI, as glTF wants
    _validate(path)
    loaded = read_mesh(path)
    assert loaded.texture is not None and len(loaded.faces) == len(figure.faces)


def test_vertex_colours_are_linear_in_gltf_and_srgb_in_ply(figure, tmp_path):
    from m3d.formats.images import srgb_to_linear

    mesh = _vertex_coloured(figure)
    mesh = ExportMesh(mesh.vertices, mesh.faces, vertex_colors=np.full_like(mesh.vertices, 0.5))
    (glb,) = trimesh.load(_write(EXPORTERS[".glb"](mesh, "s"), tmp_path)).geometry.values()
    stored = np.asarray(glb.visual.vertex_attributes["color"])[:, :3] / 255
    assert np.allclose(stored, srgb_to_linear(np.array([0.5])), atol=0.5 / 255)  # 0.214
    ply = trimesh.load(_write(EXPORTERS[".ply"](mesh, "s"), tmp_path), process=False)
    assert np.allclose(ply.visual.vertex_colors[:, :3] / 255, 0.5, atol=0.5 / 255)
    for path in (tmp_path / "s.glb", tmp_path / "s.ply"):
        assert np.allclose(read_mesh(path).vertex_colors, 0.5, atol=1 / 255)


def test_a_file_m3d_did_not_write_keeps_its_origin(tmp_path):
    box = trimesh.creation.box((1, 2, 3))
    box.apply_translation((5, 0, 0))
    box.export(tmp_path / "b.ply")
    box.export(tmp_path / "b.glb")
    ply, glb = read_mesh(tmp_path / "b.ply"), read_mesh(tmp_path / "b.glb")
    # PLY's +X (a quarter turn of the world about the vertical), as glTF's, is the world's +Y.
    assert np.allclose(ply.vertices.mean(0), (0, 5, 0), atol=1e-6)
    assert np.allclose(glb.vertices.mean(0), (0, 5, 0), atol=1e-6)
    assert np.ptp(ply.vertices[:, 2]) == 3 and np.ptp(glb.vertices[:, 2]) == 2  # Z up, Y up


def test_auto_faces_stay_within_the_bound_and_a_plain_shape_gets_few_charts(sphere_dmtet):
    from m3d.geometry.cleanup import clean, surface_distance
    from m3d.geometry.uv import chart_count, coverage
    from m3d.stages.export import source_surface

    surface = source_surface(sphere_dmtet, "d.m3d", 128)
    full = clean(surface.vertices, surface.faces)
    cfg = ExportConfig(texture_size=512)
    mesh = export(sphere_dmtet, "d.m3d", cfg)
    assert len(mesh.faces) < len(full[1]) / 3, (len(mesh.faces), len(full[1]))
    diagonal = float(np.linalg.norm(full[0].max(0) - full[0].min(0)))
    welded = trimesh.Trimesh(mesh.vertices, mesh.faces)  # merged by position
    distance = surface_distance(*full, np.asarray(welded.vertices), np.asarray(welded.faces))
    assert distance <= 1.2 * cfg.max_error * diagonal  # sampled: a little slack
    assert chart_count(mesh.faces) <= 16 and coverage(mesh.uv, mesh.faces) >= 0.5


def test_auto_faces_never_exceed_the_budget_however_rough_the_surface():
    from m3d.geometry.cleanup import clean, decimate_within, surface_distance

    sphere = trimesh.creation.icosphere(5, 0.5)  # 20,480 faces, roughened beyond the bound
    g = np.random.default_rng(0)
    rough = np.asarray(sphere.vertices) * (1 + 0.02 * g.standard_normal((len(sphere.vertices), 1)))
    vertices, faces = clean(rough, np.asarray(sphere.faces))
    diagonal = float(np.linalg.norm(np.ptp(vertices, 0)))
    capped = decimate_within(vertices, faces, 0.003, budget=2000)
    assert abs(len(capped[1]) - 2000) <= 100, len(capped[1])
    assert surface_distance(vertices, faces, *capped) > 0.003 * diagonal, "the bound was not met"
    smooth = clean(np.asarray(sphere.vertices), np.asarray(sphere.faces))
    within = decimate_within(*smooth, 0.003, budget=2000)
    assert len(within[1]) < 2000 and surface_distance(*smooth, *within) <= 0.0036 * diagonal


def test_a_loose_layout_is_tried_again_by_shape_and_with_other_charts_the_tightest_kept(
    sphere_dmtet, monkeypatch
):
    import m3d.geometry.uv as uv
    from m3d.geometry.cleanup import clean, decimate
    from m3d.stages.export import source_surface

    surface = source_surface(sphere_dmtet, "d.m3d", 64)
    vertices, faces = decimate(*clean(surface.vertices, surface.faces), 1500)
    monkeypatch.setattr(uv, "TARGET", 0.0)  # every layout is tight enough: no retry
    first = uv.unwrap(vertices, faces, 256)
    monkeypatch.setattr(uv, "TARGET", 1.0)  # none is: every retry is made
    retried = uv.unwrap(vertices, faces, 256)
    grown = uv.smoothed(vertices, faces).astype(np.float32)
    half = (128, 1, True)
    tried = [uv._layout(grown, faces, {}, (256, 2, False)), uv._layout(grown, faces, {}, half)]
    assert max(t.utilization for t in tried) == pytest.approx(first.utilization)
    for layout in uv._tries(grown, faces, tried, 256, 2, half):  # by shape, then other charts
        tried.append(layout)  # as unwrap does: each packing by shape must beat the best so far
    assert len(tried) > 2 + len(uv.RETRIES)  # a packing by shape beat xatlas's at least once
    best = max(uv.coverage(t.uv, t.faces) for t in tried)
    assert uv.coverage(retried.uv, retried.faces) == pytest.approx(best)
    assert retried.faces.shape == faces.shape and retried.uv.min() >= 0 and retried.uv.max() <= 1
    assert np.array_equal(retried.source[retried.faces], faces)  # the same faces, cut at seams

    def retried_anyway(*args):  # lazy, as _tries is: it fails when a layout is asked of it
        raise AssertionError("a texture under RETRY_SIZE was tried again")
        yield

    monkeypatch.setattr(uv, "_tries", retried_anyway)  # however loose, a small one is not
    small = uv.unwrap(vertices, faces, uv.RETRY_SIZE // 2)
    assert small.faces.shape == faces.shape
    with pytest.raises(AssertionError, match="was tried again"):
        uv.unwrap(vertices, faces, uv.RETRY_SIZE)


def test_chart_count_and_coverage_of_a_known_layout():
    uv = np.array([[0, 0], [0.5, 0], [0, 0.5], [1, 1], [0.5, 1], [1, 0.5]], np.float32)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    from m3d.geometry.uv import chart_count, coverage

    assert chart_count(faces) == 2 and coverage(uv, faces) == pytest.approx(0.25)
    assert chart_count(np.array([[0, 1, 2], [2, 3, 4]])) == 1


# --- the commands ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dmtet_file(sphere_dmtet, tmp_path_factory):
    path = tmp_path_factory.mktemp("sphere") / "d.m3d"
    path.write_bytes(checkpoint_to_bytes(sphere_dmtet))
    return path


def test_gltf_files_are_refused_and_written_as_a_set(m3d, dmtet_file, tmp_path):
    (tmp_path / "s.bin").write_bytes(b"old")
    out = m3d("export", str(dmtet_file), "-o", str(tmp_path / "s.gltf"), "--texture-size", "64")
    assert out.returncode == 2 and "s.bin: already exists; pass --overwrite" in out.stderr.decode()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.bin"]
    out = m3d(
        "export",
        str(dmtet_file),
        "-o",
        str(tmp_path / "s.gltf"),
        "--texture-size",
        "64",
        "--overwrite",
        "--name",
        "ball",
    )
    assert out.returncode == 0, out.stderr.decode()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.bin", "s.gltf", "s_gltf_albedo.png"]
    log = out.stderr.decode()
    assert "UV charts covering" in log and "% of it" in log, log
    tree = json.loads((tmp_path / "s.gltf").read_text())
    assert tree["nodes"][0]["name"] == "ball" and tree["images"][0]["uri"] == "s_gltf_albedo.png"
    _validate(tmp_path / "s.gltf")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-o", "{tmp}/s.glb", "--embed"], "--embed is for .gltf files, not .glb"),
        (["-o", "{tmp}/s.obj", "--name", "a\nf 1 2 3"], "give a name of printable characters"),
        (["-o", "{tmp}/s.glb", "--faces", "many"], "'auto' or a whole number"),
        (["-o", "{tmp}/s.glb", "--origin", "top"], "'top' is not one of 'bottom', 'center'"),
    ],
)
def test_export_refuses_bad_asset_options(m3d, dmtet_file, tmp_path, args, message):
    out = m3d("export", str(dmtet_file), *[a.format(tmp=tmp_path) for a in args])
    assert out.returncode == 2 and message in out.stderr.decode(), out.stderr.decode()
    assert len(out.stderr.decode().strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


def test_render_draws_every_input_on_white(m3d, dmtet_file, tmp_path):
    from m3d.formats.images import read_image

    out = m3d("export", str(dmtet_file), "-o", str(tmp_path / "s.glb"), "--texture-size", "64")
    assert out.returncode == 0, out.stderr.decode()
    for name, source in (("mesh", tmp_path / "s.glb"), ("ckpt", dmtet_file)):
        out = m3d(
            "render",
            str(source),
            "-o",
            str(tmp_path / f"{name}.png"),
            "--views",
            "2",
            "--size",
            "32",
        )
        assert out.returncode == 0, out.stderr.decode()
        corner = read_image(tmp_path / f"{name}.png")[1, 1]
        assert (corner >= 250).all(), (name, corner)
    out = m3d(
        "render",
        str(dmtet_file),
        "-o",
        str(tmp_path / "env.png"),
        "--views",
        "2",
        "--size",
        "32",
        "--background",
        "environment",
    )
    assert out.returncode == 0 and not (read_image(tmp_path / "env.png")[1, 1] >= 250).all()
    out = m3d(
        "render",
        str(tmp_path / "s.glb"),
        "-o",
        str(tmp_path / "x.png"),
        "--background",
        "environment",
    )
    assert out.returncode == 2 and "a mesh file has no environment map" in out.stderr.decode()
    assert not (tmp_path / "x.png").exists()


def test_the_decimation_distance_is_the_same_in_every_call():
    """Measured the same way each time, so the first export of a process and its later ones
    decimate alike (pymeshlab's own face sampling draws from a random state the process keeps)."""
    from m3d.geometry.cleanup import quadric_decimation, surface_distance

    sphere = trimesh.creation.icosphere(4)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    coarse = quadric_decimation(vertices, faces, 300)
    distances = [surface_distance(vertices, faces, *coarse) for _ in range(3)]
    assert distances[0] == distances[1] == distances[2] > 0
    # A true Hausdorff distance: the coarse sphere's chords sag inside the unit sphere.
    assert 0.005 < distances[0] < 0.1
