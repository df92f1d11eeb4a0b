"""Command-line options generated from the stage configs, so that `--help`, docs/configs.md and
the code cannot drift: a field's option is `--field-name`, of the field's type and bounds, with
the field's docstring as help and the presets' values as its default. An option left out is
None: the preset's value (or, on --resume, the run's) stands."""

import math
import typing
from collections.abc import Callable, Sequence
from dataclasses import fields

import click

from m3d.cli.common import device_option
from m3d.formats.configs import MAX_COUNT, field_type
from m3d.formats.manifest import SEEDS

SCORED = ("iters", "batch", "resolution", "guidance_scale", "pixel_weight", "pixel_guidance_scale")
"""The scoring options of edit and refine (refine --as field takes them as edit's)."""
EXTRACT_OPTIONS = ("grid", "threshold")
"""The extract stage's options (m3d extract, and refine of a field)."""


def config_options(cls: type, names: Sequence[str], metavars: dict[str, str] | None = None):
    """Options for the fields `names` of the config class `cls`, in that order."""

    def decorate(f: Callable) -> Callable:
        for name in reversed(names):
            f = _option(cls, name, (metavars or {}).get(name))(f)
        return f

    return decorate


def option_help(cls: type, name: str) -> str:
    """A field's docstring, then the presets' values when the docstring does not give them."""
    from m3d.stages.config import field_docs

    text = " ".join(field_docs(cls)[name].split())
    values = _preset_values(cls, name)
    if "[default:" in text:
        return text
    if not values:  # a config outside the presets: its field's own default
        default = next(f.default for f in fields(cls) if f.name == name)
        return text if default is None else f"{text} [default: {default}]"
    if len(set(values.values())) == 1:
        return f"{text} [default: {next(iter(values.values()))}]"
    return f"{text} [default: {', '.join(f'{v} ({p})' for p, v in values.items())}]"


def stage_prior_options(default: str, other: str | None = None):
    """--prior PRIOR (nothing: the builtin `default` prior; `other`: the other builtin one the
    stage also takes) and --negative-prompt, as every optimizing command has them."""
    others = f"builtin:{other}, " if other else ""
    help_text = (
        f"builtin (default: the builtin {default} prior), {others}a prior file, onnx:DIR or "
        "diffusers:PATH."
    )

    def decorate(f: Callable) -> Callable:
        f = click.option(
            "--negative-prompt", default=None, help="What the views should not look like."
        )(f)
        return click.option(
            "--prior", "prior_value", default=None, metavar="PRIOR", help=help_text
        )(f)

    return decorate


def preset_option(f: Callable) -> Callable:
    """--preset paper|cpu, and --device (a preset's default depends on it)."""
    from m3d.stages.config import PRESETS

    f = click.option(
        "--preset",
        metavar="|".join(PRESETS),
        default=None,
        help="paper or cpu [default: cpu, paper on CUDA].",
    )(f)
    return device_option(f)


class Checked(click.ParamType):
    """A text value that a config field's rule (`check(value) -> problem or None`) accepts."""

    name = "text"

    def __init__(self, rule) -> None:
        self.rule = rule

    def convert(self, value, param, ctx) -> str:
        problem = self.rule.check(value)
        if problem:
            self.fail(f"{value!r}: give {problem}", param, ctx)
        return value


class Seed(click.ParamType):
    """An integer that fits in 64 bits, as a checkpoint records it."""

    name = "integer"

    def convert(self, value, param, ctx) -> int:
        number = click.INT.convert(value, param, ctx)
        if number not in SEEDS:
            self.fail(f"{value} is not a 64-bit integer (-2**63 to 2**63 - 1).", param, ctx)
        return number


class Finite(click.FloatRange):
    """A finite number (NaN and infinities refused), within the bounds given, if any: the type
    of every float option."""

    def convert(self, value, param, ctx) -> float:
        number = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        return super().convert(number, param, ctx)


def count(low: int = 1, high: int = MAX_COUNT):
    """The type of an option that counts iterations, steps or saves: at most MAX_COUNT."""
    return click.IntRange(low, high)


def seed_option(default: int | None = 0, help: str = "Random seed."):
    """--seed N: any 64-bit integer."""
    show = {"show_default": True} if default is not None else {}
    return click.option("--seed", type=Seed(), default=default, help=help, **show)


def _option(cls: type, name: str, metavar: str | None):
    hint = typing.get_type_hints(cls, include_extras=True)[name]
    base, rules = field_type(hint)
    flag = "--" + name.replace("_", "-")
    help_text = option_help(cls, name)
    if base is bool:
        return click.option(f"{flag}/--no-{flag[2:]}", name, default=None, help=help_text)
    kind = _click_type(base, rules)
    return click.option(flag, name, type=kind, default=None, metavar=metavar, help=help_text)


class Numbers(click.ParamType):
    """Comma-separated finite numbers ("50,50"), as many as the field's tuple holds, which
    the field's rules accept."""

    name = "numbers"

    def __init__(self, count: int, rules: tuple) -> None:
        self.count, self.rules = count, rules

    def convert(self, value, param, ctx) -> tuple[float, ...]:
        if isinstance(value, tuple):
            return value
        parts = str(value).split(",")
        try:
            numbers = tuple(float(part) for part in parts)
        except ValueError:
            numbers = ()
        if len(numbers) != self.count or not all(math.isfinite(n) for n in numbers):
            self.fail(f"{value!r}: give {self.count} numbers separated by a comma", param, ctx)
        for rule in self.rules:
            problem = rule.check(numbers)
            if problem:
                self.fail(f"{value!r}: give {problem}", param, ctx)
        return numbers


def _click_type(base: object, rules: tuple):
    from m3d.stages.config import Between, OneOf

    if typing.get_origin(base) is tuple:
        return Numbers(len(typing.get_args(base)), rules)
    for rule in rules:
        if not isinstance(rule, Between | OneOf):
            return Checked(rule)
        if isinstance(rule, OneOf):
            return click.Choice(rule.choices)
        if isinstance(rule, Between):
            lo, hi = rule.low, rule.high
            if base is int:
                low, high = (None if v is None else int(v) for v in (lo, hi))
                return click.IntRange(low, high)
            return Finite(lo, hi)
    if base is float:
        return Finite()
    if base in (int, str):
        return base
    raise TypeError(f"no command-line option for a field of type {base!r}")


def _preset_values(cls: type, name: str) -> dict[str, object]:

    from m3d.stages.config import PRESETS

    values = {}
    for preset, configs in PRESETS.items():
        for f in fields(configs):
            cfg = getattr(configs, f.name)
            if type(cfg) is cls and getattr(cfg, name) is not None:
                values[preset] = getattr(cfg, name)
    return values
