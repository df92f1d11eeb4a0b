"""Captions of the builtin world: a small grammar, one description per caption and back.

    a red cube                    a primitive in one colour
    a red cube with white stripes a primitive with a pattern (stripes, dots, checks)
    a mushroom                    a composite in its default colours
    a mushroom with a blue cap    a composite with one part recoloured

"an" replaces "a" before a vowel. View-dependent prompts append ", front view" (side, back,
overhead), the labels of m3d.render.cameras.view_label.
"""

from dataclasses import dataclass

from m3d.errors import InputError, quoted, quoted_words
from m3d.world.appearance import COLORS, PATTERNS
from m3d.world.objects import OBJECTS, PRIMITIVES

VIEWS = ("front", "side", "back", "overhead")


@dataclass(frozen=True)
class Description:
    """One world scene: an object, a colour per part, and a pattern on the main part."""

    object: str
    colors: tuple[tuple[str, str], ...]  # (part, colour) in part order
    pattern: str = "plain"
    pattern_color: str | None = None

    def color_of(self, part: str) -> str:
        return dict(self.colors)[part]


def describe(
    obj: str,
    color: str | None = None,
    pattern: str = "plain",
    pattern_color: str | None = None,
    part: str | None = None,
) -> Description:
    """A description from its parts: `color` applies to `part` (default: the main part)."""
    spec = OBJECTS[obj]
    colors = dict(spec.colors)
    if color is not None:
        colors[part or spec.main] = color
    return Description(obj, tuple((p, colors[p]) for p in spec.part_names), pattern, pattern_color)


def caption(d: Description) -> str:
    """The one caption of a description."""
    spec = OBJECTS[d.object]
    if d.object in PRIMITIVES:
        text = f"{article(d.color_of('body'))} {d.color_of('body')} {d.object}"
        if d.pattern != "plain":
            text += f" with {d.pattern_color} {d.pattern}"
        return text
    changed = [(p, c) for p, c in d.colors if c != spec.colors[p]]
    text = f"{article(d.object)} {d.object}"
    if changed:  # the world's captions recolour one part; a scene beyond them may more
        text += " with " + " and ".join(f"{article(c)} {c} {p}" for p, c in changed)
    return text


def parse(text: str) -> Description:
    """The description of a world caption; an InputError names what is not in the world."""
    words = text.strip().lower().rstrip(".").split()
    for view in VIEWS:  # tolerate a view suffix such as ", front view"
        if text.strip().lower().endswith(f", {view} view"):
            words = words[:-2]
            words[-1] = words[-1].rstrip(",")
    known = set(COLORS) | set(OBJECTS) | set(PATTERNS) | {"a", "an", "with"}
    known |= {p for spec in OBJECTS.values() for p in spec.part_names}
    unknown = list(dict.fromkeys(w for w in words if w not in known))
    if unknown:
        raise InputError(
            f"prompt {quoted(text)}: {quoted_words(unknown)} not in the builtin world's "
            f"vocabulary ({vocabulary_line()}); use --prior diffusers:PATH for free text"
        )
    description = _parse_words(words)
    if description is None or caption(description) != " ".join(words):
        raise InputError(
            f"prompt {quoted(text)} is not a builtin-world caption; examples: 'a red cube', "
            "'a blue torus with white stripes', 'a mushroom with a blue cap' (see docs/world.md)"
        )
    return description


def _parse_words(words: list[str]) -> Description | None:
    if len(words) < 2 or words[0] not in ("a", "an"):
        return None
    if words[1] in COLORS and len(words) >= 3 and words[2] in PRIMITIVES:
        color, obj, rest = words[1], words[2], words[3:]
        if not rest:
            return describe(obj, color)
        if len(rest) == 3 and rest[0] == "with" and rest[1] in COLORS and rest[2] in PATTERNS[1:]:
            return describe(obj, color, rest[2], rest[1]) if rest[1] != color else None
        return None
    obj, rest = words[1], words[2:]
    if obj not in OBJECTS or obj in PRIMITIVES:
        return None
    if not rest:
        return describe(obj)
    spec = OBJECTS[obj]
    if len(rest) == 4 and rest[0] == "with" and rest[1] in ("a", "an") and rest[2] in COLORS:
        part, color = rest[3], rest[2]
        if part in spec.part_names and color != spec.colors[part]:
            return describe(obj, color, part=part)
    return None


def all_descriptions() -> list[Description]:
    """Every description the grammar can say, in a fixed order."""
    out = []
    for obj in PRIMITIVES:
        for color in COLORS:
            out.append(describe(obj, color))
            out += [
                describe(obj, color, pattern, other)
                for pattern in PATTERNS[1:]
                for other in COLORS
                if other != color
            ]
    for obj, spec in OBJECTS.items():
        if obj in PRIMITIVES:
            continue
        out.append(describe(obj))
        out += [
            describe(obj, color, part=part)
            for part in spec.part_names
            for color in COLORS
            if color != spec.colors[part]
        ]
    return out


def with_view(text: str, view: str) -> str:
    """A caption with its view-dependent suffix: 'a red cube, front view'."""
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}")
    return f"{text}, {view} view"


def vocabulary_line() -> str:
    objects = ", ".join(OBJECTS)
    return f"objects: {objects}; colours: {', '.join(COLORS)}; patterns: {', '.join(PATTERNS[1:])}"


def article(word: str) -> str:
    """'an' before a vowel, else 'a'."""
    return "an" if word[0] in "aeiou" else "a"
