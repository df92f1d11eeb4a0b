"""`m3d batch`: the job file and its checks, real batches through the command line (failures,
re-runs, interruptions, a sweep on a shared base, several formats into one folder, records
that name their files in the batch folder), a real local Ray cluster, and the report in a real
headless browser."""

import json
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers import M3D

from m3d.batch.jobs import read_jobs
from m3d.batch.records import check_record
from m3d.errors import InputError, M3dError

TINY = {
    "coarse": {"iters": 2, "batch": 1, "resolution": 8},
    "edit": {"iters": 2, "batch": 1, "resolution": 8},
    "refine": False,
    "export": {"texture_size": 32, "resolution": 16},
}
PAGE_CHECK = Path(__file__).parent / "viewers" / "page_check.mjs"


def run(args: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(args, stdin=subprocess.DEVNULL, capture_output=True, timeout=timeout)


def _jsonl(path: Path, *jobs: dict) -> Path:
    path.write_text("".join(json.dumps(job) + "\n" for job in jobs))
    return path


# --- the job file ------------------------------------------------------------------------------


def test_prompt_lines_skip_blanks_and_comments(tmp_path):
    path = tmp_path / "prompts.txt"
    path.write_text("# my assets\na red cube\n\n  a blue sphere  \n# done\n")
    jobs = read_jobs(path)
    assert [(j.prompt, j.where) for j in jobs] == [
        ("a red cube", f"{path}:2"),
        ("a blue sphere", f"{path}:4"),
    ]
    assert [j.name for j in jobs] == ["a-red-cube", "a-blue-sphere"]
    assert len({j.id for j in jobs}) == 2 and all(j.id.startswith(j.name) for j in jobs)


def test_a_sweep_expands_to_the_product_and_shares_its_base(tmp_path):
    path = tmp_path / "sweep.toml"
    path.write_text(
        '[[job]]\nprompt = "a red cube"\n\n'
        '[[job]]\nname = "s"\nprompt = "a {colour} {shape}"\nbase = "a white sphere"\n'
        'vars = { colour = ["blue", "green"], shape = ["cube", "torus"] }\nseed = 3\n'
    )
    jobs = read_jobs(path)
    names = [j.name for j in jobs]
    assert names == [
        "a-red-cube",
        "s-base",
        "s-blue-cube",
        "s-blue-torus",
        "s-green-cube",
        "s-green-torus",
    ]
    variants = jobs[2:]
    assert {j.prompt for j in variants} == {
        "a blue cube",
        "a blue torus",
        "a green cube",
        "a green torus",
    }
    assert all(j.source == "s-base" and j.sweep == "s" and j.seed == 3 for j in variants)
    assert jobs[1].prompt == "a white sphere" and jobs[1].where == f"{path}:4"
    assert variants[0].values == {"colour": "blue", "shape": "cube"}


def test_a_seed_list_is_a_seed_sweep_and_ids_follow_the_content(tmp_path):
    jobs = read_jobs(_jsonl(tmp_path / "j.jsonl", {"prompt": "a red cube", "seed": [0, 1, 2]}))
    assert [j.seed for j in jobs] == [0, 1, 2] and len({j.id for j in jobs}) == 3
    again = read_jobs(_jsonl(tmp_path / "k.jsonl", {"prompt": "a red cube", "seed": [0, 1, 2]}))
    assert [j.id for j in again] == [j.id for j in jobs], "the same content, the same ids"
    other = read_jobs(
        _jsonl(tmp_path / "l.jsonl", {"prompt": "a red cube", "seed": [0], "coarse": {"iters": 5}})
    )
    assert other[0].id != jobs[0].id


def test_an_edit_comes_after_the_job_it_edits(tmp_path):
    path = _jsonl(
        tmp_path / "j.jsonl",
        {"name": "blue", "prompt": "a blue cube", "from": "red"},
        {"name": "red", "prompt": "a red cube"},
    )
    jobs = read_jobs(path)
    assert [j.name for j in jobs] == ["red", "blue"] and jobs[1].source == "red"


@pytest.mark.parametrize(
    ("lines", "line", "message"),
    [
        (['{"prompt": "a red cube", "colour": 1}'], 1, "unknown key 'colour'"),
        (['{"prompt": "a red cube"}', "{oops"], 2, "not JSON"),
        (['{"prompt": "a red cube", "from": "nobody"}'], 1, "from 'nobody': no job of that name"),
        (
            [
                '{"name": "a", "prompt": "a red cube", "from": "b"}',
                '{"name": "b", "prompt": "a blue cube", "from": "a"}',
            ],
            1,
            "a cycle of edits",
        ),
        (['{"prompt": "a red dragon"}'], 1, "not in the builtin world's vocabulary"),
        (['{"prompt": "a {colour} cube"}'], 1, "the prompt has braces but the job no vars"),
        (['{"prompt": "a {shape} cube", "vars": {"colour": ["red"]}}'], 1, "uses {shape}, which"),
        (['{"prompt": "a {c} cube", "vars": "red"}'], 1, "vars is a table of lists"),
        (['{"prompt": "a red cube", "from": ["x"]}'], 1, "from: give a non-empty string"),
        (['{"prompt": "a red cube", "coarse": {"iters": true}}'], 1, "give a value, not true"),
        (['{"prompt": "a red cube", "edit": {"keep_geometry": 1}}'], 1, "give true or false"),
        (
            [
                '{"name": "Red Cube", "prompt": "a red cube"}',
                '{"name": "red-cube", "prompt": "a red cube"}',
            ],
            2,
            "the same job as",
        ),
        (['{"prompt": "a red cube"}', '{"prompt": "a red cube"}'], 2, "a second job named"),
        (['{"prompt": "a red cube", "formats": ["fbx"]}'], 1, "formats: 'fbx'"),
        (['{"prompt": "a red cube", "coarse": {"itres": 3}}'], 1, "has no option --itres"),
        (['{"prompt": "a red cube", "prior": "missing.prior"}'], 1, "no such file or folder"),
        (['{"prompt": "a red cube", "seed": "zero"}'], 1, "give a 64-bit integer"),
        (['{"prompt": "a red cube", "preset": "fast"}'], 1, "use cpu or paper"),
        (
            ['{"prompt": "a red cube", "vars": {"colour": ["red", "blue"]}}'],
            1,
            "vars.colour: the prompt does not use {colour}, so every value would make the same",
        ),
        (
            ['{"prompt": "a {colour} cube", "vars": {"colour": ["red"], "size": [1, 2]}}'],
            1,
            "vars.size: the prompt does not use {size}",
        ),
        (['{"prompt": "a {colour!r} cube", "vars": {"colour": ["red"]}}'], 1, "as {colour}"),
        (['{"prompt": "a {colour:>9} cube", "vars": {"colour": ["red"]}}'], 1, "as {colour}"),
        (['{"prompt": "a {c} cube", "vars": {"c": ["red"], "a\\nb": [1]}}'], 1, "vars: 'a\\nb'"),
        (['{"prompt": "a red cube", "coarse": {"it\\ners": 1}}'], 1, "coarse.'it\\ners': m3d"),
        (['{"prompt": "a red cube", "name": "' + "n" * 5000 + '"}'], 1, "name: 5,000 characters"),
        (["[" * 65 + "]" * 65], 1, "nested deeper than 64 levels"),
        (['{"prompt": "a red cube", "seed": 1e400}'], 1, "not JSON (1e400 is too large"),
    ],
)
def test_every_problem_is_one_error_naming_the_file_and_line(tmp_path, lines, line, message):
    path = tmp_path / "jobs.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as error:
        read_jobs(path)
    assert str(error.value).startswith(f"{path}:") and message in str(error.value)
    assert f"{path}:{line}:" in str(error.value), str(error.value)


def test_every_value_of_a_sweep_is_used_and_the_seed_may_be_swept_alone(tmp_path):
    path = _jsonl(
        tmp_path / "j.jsonl",
        {
            "name": "s",
            "prompt": "a {colour} cube",
            "vars": {"colour": ["red", "blue"]},
            "seed": [1, 2],
        },
        {"name": "t", "prompt": "a {colour} torus", "vars": {"colour": ["red"], "seed": [3, 4]}},
    )
    jobs = read_jobs(path)
    assert [(j.prompt, j.seed) for j in jobs] == [
        ("a red cube", 1),
        ("a red cube", 2),
        ("a blue cube", 1),
        ("a blue cube", 2),
        ("a red torus", 3),
        ("a red torus", 4),
    ]
    assert jobs[0].variables == {"colour": ["red", "blue"], "seed": [1, 2]}, "the whole sweep"


def test_a_sweep_past_the_limit_is_refused_before_it_is_expanded(tmp_path):
    """3 variables of 100 values: 10^6 jobs, refused by counting (no job made), in well under
    a second, naming the entry; --max-jobs raises the limit, within its own bounds."""
    values = {name: [f"{name}{i}" for i in range(100)] for name in "abc"}
    path = _jsonl(
        tmp_path / "j.jsonl", {"prompt": "a red cube"}, {"prompt": "{a}{b}{c}", "vars": values}
    )
    start = time.monotonic()
    with pytest.raises(InputError) as error:
        read_jobs(path)
    assert time.monotonic() - start < 1.0
    assert str(error.value) == (
        f"{path}: 1,000,001 jobs, more than --max-jobs 1,000; {path}:2 alone makes 1,000,000; "
        "give fewer values, split the file, or raise --max-jobs"
    )
    sweep = {"prompt": "a {colour} cube", "vars": {"colour": ["red", "blue"]}, "base": "a red cube"}
    path = _jsonl(tmp_path / "k.jsonl", sweep)
    with pytest.raises(InputError, match="3 jobs, more than --max-jobs 2"):
        read_jobs(path, max_jobs=2)  # two variants and their base
    assert len(read_jobs(path, max_jobs=3)) == 3


def test_the_batch_says_how_many_jobs_before_any_work(m3d, tmp_path):
    path = tmp_path / "j.toml"
    path.write_text(
        '[[job]]\nprompt = "a red cube"\n\n[[job]]\nname = "c"\nprompt = "a {colour} cube"\n'
        'base = "a red cube"\nvars = { colour = ["blue", "green"] }\n'
    )
    out = tmp_path / "out"
    result = m3d("batch", str(path), "-o", str(out), "--dry-run")
    assert result.returncode == 0 and result.stdout == b""
    assert result.stderr.decode() == f"batch: {path}: 4 jobs, 0 done before in {out}, 4 to run\n"
    assert not out.exists(), "a dry run writes nothing"
    big = _jsonl(
        tmp_path / "big.jsonl", {"prompt": "{a}{b}", "vars": {"a": [1] * 99, "b": [2] * 99}}
    )
    result = m3d("batch", str(big), "-o", str(out))
    lines = result.stderr.decode().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and "9,801 jobs, more than" in lines[0]
    refused = m3d("batch", str(big), "-o", str(out), "--max-jobs", "1000000")
    assert refused.returncode == 2 and "--max-jobs" in refused.stderr.decode()
    assert not out.exists()


@pytest.mark.parametrize("suffix", [".txt", ".jsonl"])
def test_a_200000_character_prompt_is_one_short_line(tmp_path, suffix):
    """Through the real command: exit 2 with one line, not the prompt echoed back."""
    prompt = ("a red cube " * 18_182).strip()  # 200,001 characters
    path = tmp_path / f"long{suffix}"
    path.write_text(json.dumps({"prompt": prompt}) + "\n" if suffix == ".jsonl" else prompt + "\n")
    result = run([str(M3D), "batch", str(path), "-o", str(tmp_path / "out")], timeout=120)
    lines = result.stderr.decode().splitlines()
    assert result.returncode == 2 and len(lines) == 1, lines
    assert lines[0] == (
        f"m3d batch: error: {path}:1: prompt: 200,001 characters, more than the 4096 it may have"
    )
    assert not (tmp_path / "out").exists()


def test_usd_formats_and_several_formats_of_a_job_are_read(tmp_path, monkeypatch):
    pytest.importorskip("pxr", reason="USD export needs usd-core: pip install 'm3d[usd]'")
    path = _jsonl(
        tmp_path / "j.jsonl", {"prompt": "a red cube", "formats": ["obj", "gltf", "usdz"]}
    )
    (job,) = read_jobs(path)
    assert job.formats == ("obj", "gltf", "usdz")
    for fmt in ("usda", "usdc", "usdz"):
        assert read_jobs(_jsonl(tmp_path / "k.jsonl", {"prompt": "a red cube", "formats": fmt}))
    monkeypatch.setitem(sys.modules, "pxr", None)  # usd-core as if not installed
    with pytest.raises(M3dError) as error:
        read_jobs(path)
    assert str(error.value) == (
        f"{path}:1: formats: usdz: USD files (.usda, .usdc, .usdz) need Pixar's usd-core: "
        "pip install 'm3d[usd]'"
    )


def test_toml_jobs_are_named_by_their_header_lines(tmp_path):
    path = tmp_path / "j.toml"
    path.write_text('[[ job ]]\nprompt = "a red cube"\n\n[[job]]  # two\nprompt = "a blue cube"\n')
    assert [j.where for j in read_jobs(path)] == [f"{path}:1", f"{path}:4"]
    path.write_text('[job]\nprompt = "a red cube"\n')
    with pytest.raises(InputError, match="holds \\[\\[job\\]\\] tables"):
        read_jobs(path)


def test_a_bad_job_file_exits_2_before_any_work(m3d, tmp_path):
    path = _jsonl(tmp_path / "j.jsonl", {"prompt": "a red cube"}, {"prompt": "a red dragon"})
    out = m3d("batch", str(path), "-o", str(tmp_path / "out"))
    assert out.returncode == 2 and f"{path}:2:" in out.stderr.decode()
    assert len(out.stderr.decode().strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
    missing = m3d("batch", str(tmp_path / "none.txt"), "-o", str(tmp_path / "out"))
    assert missing.returncode == 2 and "no such job file" in missing.stderr.decode()


# --- real batches ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def batch_run(tmp_path_factory):
    """A real batch of 8 tiny jobs through the command line, 2 at a time: five plain ones (two
    failing on purpose, one in refine, one for its export options before any stage; one
    exporting three formats into its folder, USD first, one exporting USD alone) and a sweep of
    two colour edits on a shared base; six can start at once."""
    folder = tmp_path_factory.mktemp("batch")
    jobs = _jsonl(
        folder / "jobs.jsonl",
        {"prompt": "a red cube", **TINY},
        {"prompt": "a white torus", **TINY, "formats": ["usdz", "obj", "gltf"]},
        {"name": "usd-only", "prompt": "a blue cube", **TINY, "formats": ["usda"]},
        {"name": "broken", "prompt": "a blue sphere", **TINY, "refine": {"threshold": "999"}},
        {"name": "embedded", "prompt": "a red cone", **TINY, "export": {"embed": True}},
        {
            "name": "cubes",
            "prompt": "a {colour} cube",
            "base": "a red cube",
            "vars": {"colour": ["blue", "green"]},
            **TINY,
            "formats": ["glb", "ply"],
        },
    )
    out = folder / "out"
    result = run([str(M3D), "batch", str(jobs), "-o", str(out), "--jobs", "2"], timeout=600)
    return jobs, out, result


def _results(out: Path) -> dict[str, dict]:
    lines = (out / "results.jsonl").read_text().splitlines()
    return {r["name"]: r for r in map(json.loads, lines)}


def test_a_batch_makes_every_job_and_records_the_failure(batch_run):
    jobs, out, result = batch_run
    stderr = result.stderr.decode()
    assert result.returncode == 1, stderr  # one job failed
    assert stderr.startswith(f"batch: {jobs}: 8 jobs, 0 done before in {out}, 8 to run\n")
    assert "batch: 6 done, 2 failed, 0 not run, of 8" in stderr
    results = _results(out)
    assert set(results) == {
        "a-red-cube",
        "a-white-torus",
        "usd-only",
        "broken",
        "embedded",
        "cubes-base",
        "cubes-blue",
        "cubes-green",
    }
    broken = results["broken"]
    assert broken["status"] == "failed" and "--threshold 999" in broken["error"]
    assert "\n" not in broken["error"]
    embedded = results["embedded"]  # its export options checked before its stages ran
    assert embedded["status"] == "failed" and embedded["seconds"] == {}
    assert embedded["error"] == (
        "export.glb: --embed is for .gltf files, not .glb; a .glb is one file already"
    )
    assert all(r["ran_on"] == {"host": socket.gethostname()} for r in results.values())
    cube = results["a-red-cube"]
    folder, job_id = out / cube["id"], cube["id"]
    assert cube["status"] == "done" and cube["files"] == [f"{job_id}/a-red-cube.glb"]
    assert cube["turntable"] == f"{job_id}/a-red-cube.turntable.png"
    assert cube["viewed"] == cube["scores"]["input"] == f"{job_id}/a-red-cube.glb"
    assert {"field.m3d", "a-red-cube.glb", "a-red-cube.turntable.png", "log.txt", "job.json"} <= {
        p.name for p in folder.iterdir()
    }
    assert cube["scores"]["iou"] is not None and set(cube["seconds"]) >= {"coarse", "render"}
    from m3d.formats.meshes import read_mesh

    assert len(read_mesh(folder / "a-red-cube.glb").faces) > 0


def test_records_name_every_file_by_its_path_in_the_batch_folder(batch_run):
    """results.jsonl and each job.json name the same files, all of which exist, by their path
    relative to the batch folder: files (side files included), turntable, viewed, scores.input
    and scores.against."""
    _, out, _ = batch_run
    for name, record in _results(out).items():
        on_disk = json.loads((out / record["id"] / "job.json").read_text())
        check_record(on_disk)
        assert {k: on_disk.get(k) for k in record} == record, name
        if record["status"] != "done":
            continue
        scores = record["scores"] or {}
        paths = [*record["files"], record["turntable"], record["viewed"]]
        paths += [scores[k] for k in ("input", "against") if k in scores]
        for path in paths:
            assert not Path(path).is_absolute() and (out / path).is_file(), (name, path)
            assert path.startswith(record["id"] + "/") or path == scores.get("against"), path


def test_a_job_exports_several_formats_into_one_folder_and_views_one_m3d_reads(batch_run):
    """usdz, obj and gltf side by side, no file written twice; the turntable and the scores
    are of the .obj (m3d render and eval read no USD), and each file holds the same mesh."""
    _, out, _ = batch_run
    torus = _results(out)["a-white-torus"]
    job_id = torus["id"]
    names = [
        "a-white-torus.usdz",
        "a-white-torus.obj",
        "a-white-torus.mtl",
        "a-white-torus_obj_albedo.png",
        "a-white-torus.gltf",
        "a-white-torus.bin",
        "a-white-torus_gltf_albedo.png",
    ]
    assert torus["files"] == [f"{job_id}/{n}" for n in names]
    assert torus["viewed"] == torus["scores"]["input"] == f"{job_id}/a-white-torus.obj"
    folder = out / job_id
    assert "a-white-torus_obj_albedo.png" in (folder / "a-white-torus.mtl").read_text()
    gltf = json.loads((folder / "a-white-torus.gltf").read_text())
    assert [i["uri"] for i in gltf["images"]] == ["a-white-torus_gltf_albedo.png"]
    from pxr import Usd, UsdGeom

    from m3d.formats.meshes import read_mesh

    faces = {len(read_mesh(folder / f"a-white-torus.{s}").faces) for s in ("obj", "gltf")}
    stage = Usd.Stage.Open(str(folder / "a-white-torus.usdz"))
    meshes = [UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    faces |= {len(m.GetFaceVertexCountsAttr().Get()) for m in meshes}
    assert len(meshes) == 1 and len(faces) == 1 and faces.pop() > 0


def test_a_job_of_usd_alone_is_viewed_and_scored_from_its_checkpoint(batch_run):
    _, out, _ = batch_run
    usd = _results(out)["usd-only"]
    job_id = usd["id"]
    assert usd["files"] == [f"{job_id}/usd-only.usda", f"{job_id}/usd-only_usda_albedo.png"]
    assert usd["viewed"] == usd["scores"]["input"] == f"{job_id}/field.m3d"
    assert usd["scores"]["iou"] is not None
    from m3d.formats.images import read_image

    assert read_image(out / usd["turntable"]).shape[:2] == (256, 6 * 128)  # 6 views, 2 rows
    assert "@./usd-only_usda_albedo.png@" in (out / job_id / "usd-only.usda").read_text()


def test_a_sweep_runs_its_base_once_and_edits_it(batch_run):
    _, out, _ = batch_run
    results = _results(out)
    logs = "".join((out / r["id"] / "log.txt").read_text() for r in results.values())
    stages = [line[2:].split(":")[0] for line in logs.splitlines() if line.startswith("$ ")]
    assert stages.count("coarse") == 5  # the cube, the torus, the USD cube, the sphere, the base
    assert stages.count("edit") == 2
    base = results["cubes-base"]
    assert base["variables"] == {"colour": ["blue", "green"]} and base["values"] == {}
    for colour in ("blue", "green"):
        variant = results[f"cubes-{colour}"]
        assert variant["prompt"] == f"a {colour} cube" and variant["source"] == "cubes-base"
        assert f"$ edit: {out / base['id'] / 'field.m3d'} towards 'a {colour} cube'" in logs
        job_id = variant["id"]
        assert variant["files"] == [f"{job_id}/cubes-{colour}.glb", f"{job_id}/cubes-{colour}.ply"]
        assert variant["values"] == {"colour": colour}
        assert variant["variables"] == {"colour": ["blue", "green"]}
        assert variant["scores"]["iou_against"] is not None  # against the base's mesh
        assert variant["scores"]["against"] == base["viewed"] == f"{base['id']}/cubes-base.glb"


def test_a_rerun_skips_the_jobs_done(batch_run):
    jobs, out, _ = batch_run
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/field.m3d")}
    again = run([str(M3D), "batch", str(jobs), "-o", str(out), "--jobs", "2"], timeout=600)
    stderr = again.stderr.decode()
    assert again.returncode == 1 and stderr.count(" skipped ") == 6, stderr
    assert stderr.startswith(f"batch: {jobs}: 8 jobs, 6 done before in {out}, 2 to run\n")
    assert "started broken" in stderr  # a failed job is tried again
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items() if "broken" not in str(p))


def test_the_report_opens_in_a_real_browser(batch_run, tmp_path):
    _, out, _ = batch_run
    page = (out / "index.html").read_text()
    assert "m3d batch: 6 of 8 jobs done" in page and "Sweep cubes" in page
    assert page.index("cubes-base") < page.index("cubes-blue.glb"), "the base first"
    assert "http" not in page.replace("https://", "").split("<body>")[0], "no CDN"
    if not shutil.which("chromium") or not (PAGE_CHECK.parent / "node_modules").is_dir():
        pytest.skip("needs Debian's chromium and `npm ci` in tests/viewers (make test does it)")
    shot = tmp_path / "report.png"
    check = subprocess.run(
        ["node", str(PAGE_CHECK), str(out / "index.html"), str(shot)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert check.returncode == 0, check.stderr
    report = json.loads(check.stdout)
    assert report["errors"] == [] and report["broken"] == [] and report["images"] == 6, report
    from m3d.formats.images import read_image

    assert read_image(shot).shape[1] == 1280


def test_batch_report_rebuilds_the_page(m3d, batch_run):
    _, out, _ = batch_run
    (out / "index.html").unlink()
    result = m3d("batch", "report", str(out))
    assert result.returncode == 0 and (out / "index.html").is_file()
    assert "8 jobs" in result.stderr.decode()


def test_an_interrupted_batch_resumes_where_it_saved(tmp_path):
    job = {
        **TINY,
        "prompt": "a red cube",
        "preset": "cpu",
        "coarse": {"iters": 80, "batch": 1, "resolution": 8},
    }
    jobs, out = _jsonl(tmp_path / "j.jsonl", job), tmp_path / "out"
    process = subprocess.Popen(
        [str(M3D), "batch", str(jobs), "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    (job_id,) = [j.id for j in read_jobs(jobs)]
    field = out / job_id / "field.m3d"
    deadline = time.monotonic() + 120
    while not field.exists() and time.monotonic() < deadline:  # the first save (iteration 50)
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr.decode()
    assert "run again to resume the rest" in stderr.decode()
    assert field.is_file() and not (out / job_id / "job.json").exists(), "not taken for done"
    again = run([str(M3D), "batch", str(jobs), "-o", str(out)], timeout=600)
    assert again.returncode == 0, again.stderr.decode()
    log = (out / job_id / "log.txt").read_text()
    assert f"$ coarse: a red cube\n  resumed from {field}" in log
    from m3d.formats.checkpoint import read_checkpoint_file

    assert read_checkpoint_file(field).manifest.lineage[-1].iterations == 80
    assert _results(out)["a-red-cube"]["status"] == "done"


def test_a_local_ray_cluster_runs_jobs_and_returns_their_files(tmp_path):
    """Made in a worker's temporary folder, the files come back into OUTDIR and the records
    name them there (scores.input included), not where the worker made them."""
    pytest.importorskip("ray")
    jobs = _jsonl(
        tmp_path / "j.jsonl",
        {"prompt": "a red cube", **TINY},
        {"prompt": "a blue cube", **TINY, "formats": ["usdc", "glb"]},
    )
    out = tmp_path / "out"
    result = run(
        [str(M3D), "batch", str(jobs), "-o", str(out), "--ray", "--cpus", "1"], timeout=600
    )
    assert result.returncode == 0, result.stderr.decode()
    results = _results(out)
    for name in ("a-red-cube", "a-blue-cube"):
        record, job_id = results[name], results[name]["id"]
        folder = out / job_id
        assert record["status"] == "done"
        assert (folder / f"{name}.glb").is_file() and (folder / f"{name}.turntable.png").is_file()
        on_disk = json.loads((folder / "job.json").read_text())
        assert {key: on_disk.get(key) for key in record} == record
        assert record["viewed"] == record["scores"]["input"] == f"{job_id}/{name}.glb"
        assert all((out / path).is_file() for path in record["files"])
        scores = json.loads((folder / "scores.json").read_text())
        assert scores["input"] == f"{job_id}/{name}.glb"
    blue = results["a-blue-cube"]
    names = ["a-blue-cube.usdc", "a-blue-cube_usdc_albedo.png", "a-blue-cube.glb"]
    assert blue["files"] == [f"{blue['id']}/{name}" for name in names]


@pytest.fixture
def two_node_cluster():
    """A real Ray cluster of two nodes on this machine (Ray's own cluster_utils: a head and a
    worker node, each its own raylet with 1 CPU), shut down afterwards."""
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    head = {"num_cpus": 1, "include_dashboard": False}
    cluster = Cluster(initialize_head=True, head_node_args=head)
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        yield cluster
    finally:
        cluster.shutdown()


@pytest.mark.slow  # a minute; the local cluster above runs in the default suite
def test_a_two_node_ray_cluster_spreads_the_jobs_and_returns_an_edit_of_a_base(
    tmp_path, two_node_cluster
):
    jobs = _jsonl(
        tmp_path / "j.jsonl",
        {"prompt": "a red cube", **TINY},
        {"prompt": "a white torus", **TINY},
        {"name": "blue", "prompt": "a blue cube", "from": "a-red-cube", **TINY},
    )
    out = tmp_path / "out"
    result = run(
        [
            str(M3D),
            "batch",
            str(jobs),
            "-o",
            str(out),
            "--ray",
            two_node_cluster.address,
            "--cpus",
            "1",
        ],
        timeout=600,
    )
    assert result.returncode == 0, result.stderr.decode()
    results = _results(out)
    nodes = {n.node_id for n in two_node_cluster.list_all_nodes()}
    where = {name: r["ran_on"]["ray_node"] for name, r in results.items()}
    assert set(where.values()) <= nodes
    # one CPU a node and a CPU a job: the two jobs that start together run on the two nodes
    assert where["a-red-cube"] != where["a-white-torus"]
    for name, record in results.items():
        folder = out / record["id"]
        assert record["status"] == "done"
        assert json.loads((folder / "job.json").read_text())["ran_on"] == record["ran_on"]
        assert (folder / f"{name}.glb").is_file() and (folder / "field.m3d").is_file()
    assert "$ edit: " in (out / results["blue"]["id"] / "log.txt").read_text()


# --- one batch a folder, nothing left behind, a cluster that does not answer ------------------


def _descendants(pid: int) -> list[int]:
    """The processes under `pid` (children, their children, ...), from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(parent, []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def _running(pid: int) -> bool:
    """Whether process `pid` runs (a zombie, ended but not reaped, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _wait_for(check, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while not check():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.2)
    return True


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
def test_a_folder_takes_one_batch_and_a_killed_batch_leaves_no_worker_and_no_lock(tmp_path):
    """A second batch on a folder in use is refused (exit 2, one line naming the first);
    SIGKILL of the first ends its worker too (the parent-death signal: its job saves and
    stops), and the folder is free again. The batch starts with SIGINT ignored, as a background
    job of a non-interactive shell does (`m3d batch ... &` in a script): its worker still hears
    the parent-death signal."""
    job = {**TINY, "prompt": "a red cube", "coarse": {"iters": 5000, "batch": 1, "resolution": 8}}
    jobs, out = _jsonl(tmp_path / "j.jsonl", job), tmp_path / "out"
    first = subprocess.Popen(
        [str(M3D), "batch", str(jobs), "-o", str(out)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        (job_id,) = [j.id for j in read_jobs(jobs)]
        log = out / job_id / "log.txt"
        running = lambda: log.is_file() and "coarse: iteration" in log.read_text()  # noqa: E731
        assert _wait_for(running, 120), "the job's coarse stage did not start"
        second = run([str(M3D), "batch", str(jobs), "-o", str(out)], timeout=120)
        assert second.returncode == 2 and second.stdout == b""
        assert second.stderr.decode().splitlines() == [
            f"m3d batch: error: {out}: another m3d batch is running in this folder (process "
            f"{first.pid} on {socket.gethostname()}, since "
            + second.stderr.decode().split(", since ")[1].split(")")[0]
            + "); wait for it to end, or give another -o"
        ]
        workers = _descendants(first.pid)
        assert workers and all(_running(pid) for pid in workers)
        first.kill()
        first.wait(timeout=30)
        assert _wait_for(lambda: not any(_running(pid) for pid in workers), 60), [
            pid for pid in workers if _running(pid)
        ]
    finally:
        if first.poll() is None:
            first.kill()
    from m3d.batch.lock import holding
    from m3d.formats.checkpoint import read_checkpoint_file

    with holding(out):  # free: the kernel let go of the lock with its holder
        pass
    saved = read_checkpoint_file(out / job_id / "field.m3d")  # the interrupted job's save
    assert 0 < saved.manifest.lineage[-1].iterations < 5000
    assert not (out / job_id / "job.json").exists(), "not taken for done"


@pytest.fixture
def listener():
    """A TCP port on this machine that accepts connections; what it says, if anything, is up
    to the test."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    yield f"127.0.0.1:{server.getsockname()[1]}", server
    server.close()


@pytest.mark.parametrize(
    ("address", "message"),
    [
        ("not an address", "--ray 'not an address': not a Ray address; give HOST:PORT"),
        ("10.0.0.1", "--ray '10.0.0.1': not a Ray address"),
        ("host:99999", "--ray 'host:99999': not a Ray address"),
        ("http://host:6379", "--ray 'http://host:6379': not a Ray address"),
        ("127.0.0.1:1", "--ray 127.0.0.1:1: cannot connect (Connection refused); start one"),
    ],
)
def test_a_ray_address_that_is_none_or_has_no_cluster_is_one_line_at_once(
    m3d, tmp_path, address, message
):
    jobs, out = _jsonl(tmp_path / "j.jsonl", {"prompt": "a red cube"}), tmp_path / "out"
    start = time.monotonic()
    result = m3d("batch", str(jobs), "-o", str(out), "--ray", address)
    lines = result.stderr.decode().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and message in lines[0], lines
    assert time.monotonic() - start < 5 and not out.exists()


def test_a_ray_address_where_nothing_answers_times_out_in_seconds(m3d, tmp_path, listener):
    address, _ = listener
    jobs, out = _jsonl(tmp_path / "j.jsonl", {"prompt": "a red cube"}), tmp_path / "out"
    start = time.monotonic()
    result = m3d("batch", str(jobs), "-o", str(out), "--ray", address)
    waited = time.monotonic() - start
    assert result.returncode == 2 and result.stderr.decode().splitlines() == [
        f"m3d batch: error: --ray {address}: no Ray cluster answered within 5 s; start one "
        "with `ray start --head`, or give the address it printed"
    ]
    assert 5 <= waited < 15 and not out.exists()


def test_a_ray_address_where_something_else_listens_is_refused(m3d, tmp_path, listener):
    address, server = listener
    answer = threading.Thread(target=lambda: server.accept()[0].sendall(b"HTTP/1.1 400 \r\n\r\n"))
    answer.start()
    jobs, out = _jsonl(tmp_path / "j.jsonl", {"prompt": "a red cube"}), tmp_path / "out"
    result = m3d("batch", str(jobs), "-o", str(out), "--ray", address)
    answer.join()
    assert result.returncode == 2 and result.stderr.decode().splitlines() == [
        f"m3d batch: error: --ray {address}: what listens there is not a Ray cluster; start one "
        "with `ray start --head`, or give the address it printed"
    ]


@pytest.mark.slow  # Ray's agents notice in about a minute that their raylet is gone
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
def test_a_killed_batch_on_a_local_ray_leaves_no_ray_process(tmp_path):
    pytest.importorskip("ray")
    job = {**TINY, "prompt": "a red cube", "coarse": {"iters": 5000, "batch": 1, "resolution": 8}}
    jobs, err = _jsonl(tmp_path / "j.jsonl", job), tmp_path / "stderr"
    with open(err, "wb") as stderr:
        batch = subprocess.Popen(
            [str(M3D), "batch", str(jobs), "-o", str(tmp_path / "out"), "--ray"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=stderr,
        )
    try:
        assert _wait_for(lambda: b"started" in err.read_bytes(), 180), err.read_bytes()
        time.sleep(5)  # the task is running on its Ray worker
        ray_processes = _descendants(batch.pid)
        assert len(ray_processes) >= 3  # at least the GCS, the raylet and the job's worker
        batch.kill()
        batch.wait(timeout=30)
        assert _wait_for(lambda: not any(_running(pid) for pid in ray_processes), 180), [
            Path(f"/proc/{pid}/cmdline").read_bytes()[:80] for pid in ray_processes if _running(pid)
        ]
    finally:
        if batch.poll() is None:
            batch.kill()


def test_ray_not_installed_is_one_line_before_any_work(m3d, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray as if not installed
    jobs, out = _jsonl(tmp_path / "j.jsonl", {"prompt": "a red cube"}), tmp_path / "out"
    result = m3d("batch", str(jobs), "-o", str(out), "--ray")
    assert result.returncode == 2 and result.stderr.decode().splitlines() == [
        "m3d batch: error: --ray needs Ray, which is not installed: pip install 'm3d[ray]'"
    ]
    assert not out.exists()


def test_an_outdir_that_cannot_be_made_is_one_line(m3d, tmp_path):
    jobs = _jsonl(tmp_path / "j.jsonl", {"prompt": "a red cube"})
    out = jobs / "out"  # under a file
    result = m3d("batch", str(jobs), "-o", str(out))
    assert result.returncode == 2 and result.stderr.decode().splitlines() == [
        f"m3d batch: error: {out}: cannot be made (Not a directory); give another -o"
    ]
