"""The job file of `m3d batch`: what each job makes, checked as a whole before any work.

Three forms, by extension:

- `.jsonl`: one JSON object a line; `.toml`: `[[job]]` tables; both with the keys of `KEYS`;
- anything else: one prompt a line (blank lines and `#` comments skipped), every job with the
  defaults.

A job with `vars` is a sweep: its prompt is a template (`"a {colour} cube"`) expanded over the
product of the variables' values, each of which the template uses; `seed` may be a list, which
sweeps it too. With `base`, a sweep shares one base: a job of the base prompt runs the coarse
stage once, and every variant edits its field (`m3d edit`) instead of starting from nothing.
`from` names another job whose field this one edits.

A file makes at most `max_jobs` jobs (BatchConfig, `--max-jobs`), counted before any sweep is
expanded; a text (a prompt, a name) has at most `TEXT_CHARS` characters.

A job's id is its name's slug and a hash of everything that decides its result (prompt, seed,
preset, stage options, formats, the priors' identities and weights' hashes, the base job's id
and m3d's version), so that a re-run finds the jobs it has already done.
"""

import contextlib
import hashlib
import itertools
import json
import math
import re
import string
import tomllib
import typing
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from m3d import __version__
from m3d.errors import InputError, M3dError, quoted
from m3d.formats import json_text
from m3d.formats.configs import coerce, config_to_dict, field_type
from m3d.formats.mesh_export import EXPORTERS, exporter_for, slug
from m3d.priors.load import parse_prior, prior_ref
from m3d.priors.references import DIRECTIONS
from m3d.stages.config import (
    PRESETS,
    BatchConfig,
    CoarseConfig,
    EditConfig,
    ExportConfig,
    ExtractConfig,
    RefineConfig,
)
from m3d.world.captions import parse

STAGE_CONFIGS = {
    "coarse": (CoarseConfig,),
    "edit": (EditConfig,),
    "refine": (RefineConfig, ExtractConfig),
    "export": (ExportConfig,),
}
"""The configs whose fields a job's table of each stage may set (refine: its extraction's too)."""
RECORDED = ("pixel_prior", "base_prompt", "style_image", "reference_images")
"""Config fields a stage fills in as it runs: not settings."""
STAGE_KEYS = tuple(STAGE_CONFIGS)
KEYS = {
    "name": "a name for the job, unique in the file (default: from the prompt)",
    "prompt": "what to make (a template with {variables} in a sweep)",
    "negative_prompt": "what the views should not look like",
    "seed": "random seed (a list: a seed sweep)",
    "preset": "cpu or paper (default: m3d's for the device)",
    "prior": "prior of the coarse stage and of edits (default: the builtin one)",
    "refine_prior": "prior of the refine stage (default: the builtin latent prior)",
    "style": "a style image guiding every view of coarse (or the edit) and refine ({variables})",
    "reference": "content images by view ({'front': 'f.png'}), as --reference ({variables})",
    "coarse": "options of m3d coarse, by name ({'iters': 200})",
    "edit": "options of m3d edit",
    "refine": "options of m3d refine, or false to export the coarse field",
    "export": "options of m3d export",
    "formats": "mesh files to export (default: ['glb'])",
    "vars": "a sweep: variable name -> list of values, used in the prompt as {name}",
    "base": "a sweep's shared base prompt: coarse once, then an edit for each variant",
    "from": "the name of the job whose field this one edits",
}
FORMATS = tuple(suffix.lstrip(".") for suffix in EXPORTERS)
TEXT_CHARS = 4096
"""The most characters of a prompt, a name or a prior (a text encoder reads 77 tokens)."""


@dataclass(frozen=True)
class Job:
    """One asset to make: the settings of its stages, and where it came from in the file."""

    name: str
    prompt: str
    where: str  # FILE:LINE, for messages
    negative_prompt: str = ""
    seed: int = 0
    preset: str | None = None
    prior: str | None = None
    refine_prior: str | None = None
    coarse: dict = field(default_factory=dict)
    edit: dict = field(default_factory=dict)
    refine: dict | None = field(default_factory=dict)  # None: no refine stage
    export: dict = field(default_factory=dict)
    formats: tuple[str, ...] = ("glb",)
    source: str | None = None  # the name of the job whose field this one edits
    sweep: str | None = None  # the sweep it belongs to
    values: dict = field(default_factory=dict)  # its variables' values in the sweep
    variables: dict = field(default_factory=dict)  # the sweep's variables: name -> values
    style: str | None = None  # the --style image of its optimizing stages
    reference: dict = field(default_factory=dict)  # the --reference images, by view
    id: str = ""

    def record(self) -> dict:
        """JSON-ready, as results.jsonl and a job's job.json hold it."""
        return {**asdict(self), "formats": list(self.formats)}


def read_jobs(path: Path, max_jobs: int = BatchConfig.max_jobs) -> list[Job]:
    """Every job of a job file, sweeps expanded, checked, with ids; bases before their edits.
    A file that would make more than `max_jobs` jobs is refused before any is made."""
    if not path.is_file():
        raise InputError(f"{path}: {'is a directory' if path.is_dir() else 'no such job file'}")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file; give prompt lines, .jsonl or .toml") from None
    entries = _entries(path, text)
    if not entries:
        raise InputError(f"{path}: no jobs (one prompt a line, or .jsonl / .toml)")
    _check_count(path, entries, max_jobs)
    jobs: list[Job] = []
    for where, entry in entries:
        jobs += _expand(where, entry)
    _check_names(jobs)
    jobs = _with_ids(_ordered(jobs))
    check_prompts(jobs)
    return jobs


def _entries(path: Path, text: str) -> list[tuple[str, dict]]:
    """(FILE:LINE, raw job) of each job in the file."""
    suffix = path.suffix.lower()
    if suffix == ".jsonl":
        entries = []
        for number, line in enumerate(text.splitlines(), 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            try:
                entry = json_text.loads(line)
            except json.JSONDecodeError as error:
                raise InputError(f"{path}:{number}: not JSON ({error.msg})") from None
            if not isinstance(entry, dict):
                raise InputError(f"{path}:{number}: a job is a JSON object {{...}}")
            entries.append((f"{path}:{number}", entry))
        return entries
    if suffix == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise InputError(f"{path}: not TOML ({error})") from None
        except RecursionError:
            raise InputError(f"{path}: not TOML m3d reads (nested too deeply)") from None
        unknown = sorted(set(data) - {"job"})
        tables = data.get("job", [])
        if unknown or not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
            found = f"found {unknown[0]!r}" if unknown else "found job as something else"
            raise InputError(f"{path}: a TOML job file holds [[job]] tables; {found}")
        header = re.compile(r"^\s*\[\[\s*job\s*\]\]")
        lines = [n for n, line in enumerate(text.splitlines(), 1) if header.match(line)]
        if len(lines) != len(tables):  # inline tables, or headers inside strings: no lines
            return [(f"{path} (job {i})", entry) for i, entry in enumerate(tables, 1)]
        return [(f"{path}:{line}", entry) for line, entry in zip(lines, tables, strict=True)]
    return [
        (f"{path}:{number}", {"prompt": line.strip()})
        for number, line in enumerate(text.splitlines(), 1)
        if line.strip() and not line.lstrip().startswith("#")
    ]


def _check_count(path: Path, entries: list[tuple[str, dict]], max_jobs: int) -> None:
    """Refuse a file that would make more than `max_jobs` jobs, counted without making them."""
    counts = [(_count(entry), where) for where, entry in entries]
    total = sum(count for count, _ in counts)
    if total <= max_jobs:
        return
    largest, where = max(counts, key=lambda c: c[0])
    alone = f"; {where} alone makes {largest:,}" if largest > 1 else ""
    raise InputError(
        f"{path}: {total:,} jobs, more than --max-jobs {max_jobs:,}{alone}; "
        "give fewer values, split the file, or raise --max-jobs"
    )


def _count(entry: dict) -> int:
    """How many jobs an entry makes: the product of its variables' counts (a seed list counts
    as one), and its base. What is not a list here is refused later, as one job."""
    raw = entry.get("vars")
    lists = [v for v in raw.values() if isinstance(v, list)] if isinstance(raw, dict) else []
    if isinstance(entry.get("seed"), list):
        lists.append(entry["seed"])
    if not lists:
        return 1
    return math.prod(len(values) for values in lists) + ("base" in entry)


def _expand(where: str, entry: dict) -> list[Job]:
    """The jobs of one entry: itself, or a sweep's variants (and its base)."""
    unknown = sorted(set(entry) - set(KEYS))
    if unknown:
        raise InputError(f"{where}: unknown key {unknown[0]!r}; the keys are {', '.join(KEYS)}")
    prompt = _text(where, entry, "prompt", required=True)
    raw = entry.get("vars") or {}
    if not isinstance(raw, dict):
        raise InputError(f'{where}: vars is a table of lists, e.g. {{"colour": ["red"]}}')
    variables = dict(raw)
    seeds = entry.get("seed", 0)
    if isinstance(seeds, list):
        if "seed" in variables:
            raise InputError(f"{where}: seed is a list and a variable too; give one of them")
        variables["seed"] = seeds
    for name, values in variables.items():
        if not name.isidentifier():
            raise InputError(
                f"{where}: vars: {_shown(name)}: name a variable as {{colour}} names it"
            )
        if not isinstance(values, list) or not values:
            raise InputError(f"{where}: vars.{name}: give a non-empty list of values")
        if not all(isinstance(v, str | int | float) and not isinstance(v, bool) for v in values):
            raise InputError(f"{where}: vars.{name}: give strings or numbers")
        if any(isinstance(v, str) and len(v) > TEXT_CHARS for v in values):
            raise InputError(f"{where}: vars.{name}: a value of more than {TEXT_CHARS} characters")
    source = _text(where, entry, "from")
    if source is not None and "base" in entry:
        raise InputError(f"{where}: from and base: a sweep edits its base; give one of them")
    if not variables and ("{" in prompt or "}" in prompt):
        raise InputError(f"{where}: the prompt has braces but the job no vars; give vars")
    settings = _settings(where, entry)
    if variables:
        images = [settings.get("style"), *settings.get("reference", {}).values()]
        _check_template(where, prompt, variables, [p for p in images if isinstance(p, str)])
    name = _text(where, entry, "name") or _default_name(prompt, variables, settings["seed"])
    if not variables:
        if "base" in entry:
            raise InputError(f"{where}: base is for a sweep; give vars, or use from")
        return [Job(name, prompt, where, source=source, **_images(where, settings, {}))]
    jobs, base = [], None
    if "base" in entry:  # with the entry's seed, or 0 when the seed is swept
        base = f"{name}-base"
        base_settings = {**settings, "seed": 0} if "seed" in variables else settings
        base_settings = _images(where, base_settings, None)
        base_prompt = _text(where, entry, "base")
        jobs.append(Job(base, base_prompt, where, sweep=name, variables=variables, **base_settings))
    names = list(variables)
    for combination in itertools.product(*(variables[n] for n in names)):
        values = dict(zip(names, combination, strict=True))
        job_settings = dict(settings)
        if "seed" in values:
            job_settings["seed"] = _seed(where, values["seed"])
        text = prompt.format(**values)
        if len(text) > TEXT_CHARS:
            raise InputError(
                f"{where}: the prompt {quoted(text)}: more than {TEXT_CHARS} characters"
            )
        suffix = "-".join(str(v) for v in combination)
        jobs.append(
            Job(
                f"{name}-{suffix}",
                text,
                where,
                source=base or source,
                sweep=name,
                values=values,
                variables=variables,
                **_images(where, job_settings, values),
            )
        )
    return jobs


def _check_template(where: str, prompt: str, variables: dict, images: list) -> None:
    """A sweep's prompt names each variable plainly ({colour}): every one of `variables` (but
    the seed, which sweeps the seed itself, and those its `images`' paths name) and no other."""
    try:
        fields = [(f, spec, conv) for _, f, spec, conv in string.Formatter().parse(prompt)]
    except ValueError as error:
        raise InputError(f"{where}: the prompt template: {error}") from None
    fields = [(f, spec, conv) for f, spec, conv in fields if f is not None]
    if any(not f.isidentifier() or spec or conv for f, spec, conv in fields):
        raise InputError(f"{where}: the prompt template: name each variable, as {{colour}}")
    used = {f for f, _, _ in fields}
    missing = sorted(used - set(variables))
    if missing:
        raise InputError(f"{where}: the prompt uses {{{missing[0]}}}, which vars does not give")
    for path in images:  # a variable may sweep an image alone (_images checks these templates)
        with contextlib.suppress(ValueError):
            used |= {f for _, f, _, _ in string.Formatter().parse(path) if f}
    unused = [name for name in variables if name not in used and name != "seed"]
    if unused:
        raise InputError(
            f"{where}: vars.{unused[0]}: the prompt does not use {{{unused[0]}}}, so every "
            "value would make the same job; use it in the prompt, or leave it out"
        )


def _images(where: str, settings: dict, values: dict | None) -> dict:
    """`settings` with its image paths filled in with the sweep's `values` (None: a sweep's
    base, which takes only the images that are no templates)."""
    named = {"style": settings.get("style"), **settings.get("reference", {})}
    filled = {}
    for key, path in named.items():
        if path is None:
            continue
        if values is None:
            if "{" not in path:
                filled[key] = path
            continue
        try:
            filled[key] = path.format(**values)
        except (KeyError, IndexError, ValueError):
            raise InputError(
                f"{where}: {key} {path!r}: use only the sweep's {{variables}}"
            ) from None
    style = filled.pop("style", None)
    return {**settings, "style": style, "reference": filled}


def _settings(where: str, entry: dict) -> dict:
    """The keyword arguments of `Job` that an entry sets (besides name, prompt and sources)."""
    settings: dict = {
        "seed": 0 if isinstance(entry.get("seed"), list) else _seed(where, entry.get("seed", 0))
    }
    for key in ("negative_prompt", "preset", "prior", "refine_prior", "style"):
        if key in entry:
            settings[key] = _text(where, entry, key)
    if "reference" in entry:
        settings["reference"] = _references(where, entry["reference"])
    if settings.get("preset") not in (None, *PRESETS):
        raise InputError(
            f"{where}: preset {quoted(settings['preset'])}: use {' or '.join(sorted(PRESETS))}"
        )
    for stage in STAGE_KEYS:
        value = entry.get(stage, {})
        if stage == "refine" and value is False:
            settings["refine"] = None
            continue
        if not isinstance(value, dict):
            raise InputError(f"{where}: {stage}: give a table of {stage} options")
        for key, option in value.items():
            _check_option(where, stage, key, option)
        settings[stage] = dict(value)
    formats = entry.get("formats", ["glb"])
    if isinstance(formats, str):
        formats = [formats]
    bad = [f for f in formats if f not in FORMATS] if isinstance(formats, list) else [formats]
    if bad or not formats:
        raise InputError(
            f"{where}: formats: {_shown(bad[0] if bad else [])}; use some of {', '.join(FORMATS)}"
        )
    for suffix in dict.fromkeys(formats):
        try:  # an optional dependency missing (USD) is said now, not after the job's stages
            exporter_for(f"job.{suffix}")
        except M3dError as error:
            raise type(error)(f"{where}: formats: {suffix}: {error}") from None
    settings["formats"] = tuple(dict.fromkeys(formats))
    return settings


def _references(where: str, value) -> dict:
    """A job's content references: a table of view -> image path."""
    if not isinstance(value, dict) or not value:
        raise InputError(
            f'{where}: reference: give a table of images by view, {{"front": "f.png"}}'
        )
    for view, path in value.items():
        if view not in DIRECTIONS:
            raise InputError(f"{where}: reference.{view}: not a view; use {', '.join(DIRECTIONS)}")
        if not isinstance(path, str) or not path.strip():
            raise InputError(f"{where}: reference.{view}: give an image path")
    return dict(value)


def _check_option(where: str, stage: str, key: str, value) -> None:
    """A setting of a stage's table: a field of the stage's config, of its type and bounds."""
    hint = _hints(stage).get(key)
    if hint is None:
        option = f"--{key.replace('_', '-')}" if key.isidentifier() else _shown(key)
        raise InputError(f"{where}: {stage}.{_key(key)}: m3d {stage} has no option {option}")
    if not isinstance(value, str | int | float | bool | list):
        raise InputError(f"{where}: {stage}.{key}: give a number, a string, a boolean or a list")
    if isinstance(value, str) and len(value) > TEXT_CHARS:
        raise InputError(f"{where}: {stage}.{key}: more than {TEXT_CHARS} characters")
    flag = _is_flag(hint)
    if flag != isinstance(value, bool):
        wanted = "true or false" if flag else "a value, not true or false"
        raise InputError(f"{where}: {stage}.{key}: give {wanted}")
    try:
        coerce(_as_given(hint, value), hint, key)
    except InputError as error:
        raise InputError(f"{where}: {stage}.{key}: {error}") from None


def stage_options(stage: str, table: dict) -> dict:
    """A job's table of `stage` as its config's options: a number given for a text setting
    (`faces = 20000`, `threshold = 2.5`) is the text the command line would give."""
    hints = _hints(stage)
    return {key: _as_given(hints[key], value) for key, value in table.items()}


def _hints(stage: str) -> dict:
    """The type of each setting of `stage`'s table, by field name."""
    found = {}
    for cls in STAGE_CONFIGS[stage]:
        found |= typing.get_type_hints(cls, include_extras=True)
    return {k: v for k, v in found.items() if k not in RECORDED and k != "ADDED"}


def _is_flag(hint) -> bool:
    return field_type(hint)[0] is bool


def _as_given(hint, value):
    text = field_type(hint)[0] is str and isinstance(value, int | float)
    text = text and not isinstance(value, bool)
    return str(value) if text else value


def _text(where: str, entry: dict, key: str, required: bool = False) -> str | None:
    value = entry.get(key)
    if value is None and not required:
        return None
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{where}: {key}: give a non-empty string")
    text = value.strip()
    if len(text) > TEXT_CHARS:
        raise InputError(
            f"{where}: {key}: {len(text):,} characters, more than the {TEXT_CHARS} it may have"
        )
    return text


def _seed(where: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not -(2**63) <= value < 2**63:
        raise InputError(f"{where}: seed {_shown(value)}: give a 64-bit integer")
    return value


def _shown(value) -> str:
    """A value of the file as a message shows it: its repr, cut short."""
    text = repr(value)
    return text if len(text) <= 60 else text[:60] + "…"


def _key(key: str) -> str:
    """A key of a table as a message names it."""
    return key if key.isidentifier() else _shown(key)


def _default_name(prompt: str, variables: dict, seed: int) -> str:
    """The prompt's slug (a template's without its braces), and the seed when not 0."""
    text = prompt.replace("{", " ").replace("}", " ") if variables else prompt
    return slug(text) + (f"-seed-{seed}" if seed and "seed" not in variables else "")


def _check_names(jobs: list[Job]) -> None:
    """Names unique (a repeated job named apart by its seed), and every `from` known."""
    seen: dict[str, Job] = {}
    for job in jobs:
        if job.name in seen:
            first = seen[job.name]
            raise InputError(
                f"{job.where}: a second job named {job.name!r} (the first: {first.where}); "
                "give each its own name"
            )
        seen[job.name] = job
    for job in jobs:
        if job.source is not None and job.source not in seen:
            raise InputError(f"{job.where}: from {job.source!r}: no job of that name")


def _ordered(jobs: list[Job]) -> list[Job]:
    """Every job after the job it edits; a cycle is refused."""
    by_name = {job.name: job for job in jobs}
    done: dict[str, Job] = {}
    for job in jobs:
        chain, current = [], job
        while current.name not in done:
            if current.name in chain:
                raise InputError(
                    f"{current.where}: from {current.source!r}: a cycle of edits "
                    f"({' -> '.join([*chain, current.name])})"
                )
            chain.append(current.name)
            if current.source is None:
                break
            current = by_name[current.source]
        for name in reversed(chain):
            done.setdefault(name, by_name[name])
    return list(done.values())


def _with_ids(jobs: list[Job]) -> list[Job]:
    """Each job with its id, bases first (an edit's id covers its base's)."""
    defaults = {  # a job that leaves a setting to its preset is redone when the preset changes
        name: {stage: config_to_dict(cfg) for stage, cfg in vars(preset).items()}
        for name, preset in PRESETS.items()
    }
    presets = hashlib.sha256(json.dumps(defaults, sort_keys=True).encode()).hexdigest()
    identities: dict[tuple, list] = {}

    def identity(value: str | None, stage: str, where: str) -> list:
        """A prior's identity, hashed once for all the jobs that use it."""
        if (value, stage) not in identities:
            identities[value, stage] = _prior_identity(value, stage, where)
        return identities[value, stage]

    ids: dict[str, str] = {}
    seen: dict[str, Job] = {}
    done = []
    for job in jobs:
        content = {
            "prompt": job.prompt,
            "negative_prompt": job.negative_prompt,
            "seed": job.seed,
            "preset": job.preset,
            "coarse": job.coarse,
            "edit": job.edit,
            "refine": job.refine,
            "export": job.export,
            "formats": list(job.formats),
            "prior": identity(job.prior, "edit" if job.source else "coarse", job.where),
            "refine_prior": identity(job.refine_prior, "refine", job.where)
            if job.refine is not None
            else None,
            "base": ids.get(job.source) if job.source else None,
            "images": _image_identities(job),
            "m3d": __version__,
            "presets": presets,
        }
        digest = hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()
        ids[job.name] = f"{slug(job.name)[:48]}-{digest[:10]}"
        twin = seen.get(ids[job.name])
        if twin is not None:
            raise InputError(
                f"{job.where}: the same job as {twin.where} ({quoted(twin.name)}); "
                "change one, or leave one out"
            )
        seen[ids[job.name]] = job
        done.append(replace(job, id=ids[job.name]))
    return done


def _prior_identity(value: str | None, stage: str, where: str) -> list:
    """The prior's id and the hash of its weights (a missing file or folder is refused)."""
    space = {"coarse": "pixel", "edit": "latent", "refine": "latent"}[stage]
    try:
        spec = parse_prior(value, space)
        if spec.backend != "builtin" and not Path(spec.target).exists():
            raise InputError(f"prior {quoted(value)}: no such file or folder")
        ref = prior_ref(value, space)  # a pipeline folder: the identity of what it holds
    except InputError as error:
        raise InputError(f"{where}: {error}") from None
    return [ref.id, ref.sha256]


def _image_identities(job: Job) -> dict:
    """The sha256 of each image file a job is guided by (a missing one is refused)."""
    named = {"style": job.style, **job.reference} if job.style else dict(job.reference)
    found = {}
    for key, path in named.items():
        file = Path(path)
        if not file.is_file():
            raise InputError(f"{job.where}: {key} {path!r}: no such image file")
        found[key] = hashlib.sha256(file.read_bytes()).hexdigest()
    return found


def check_prompts(jobs: list[Job]) -> None:
    """Every prompt a builtin prior will read is a builtin-world caption (each prompt read
    once, however many jobs it has)."""
    read: set[str] = set()
    for job in jobs:
        priors = [job.prior] + ([job.refine_prior] if job.refine is not None else [])
        builtin = any(parse_prior(value, "pixel").backend == "builtin" for value in priors)
        if builtin and job.prompt not in read:
            try:
                parse(job.prompt)
            except InputError as error:
                raise InputError(f"{job.where}: {error}") from None
            read.add(job.prompt)
