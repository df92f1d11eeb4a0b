"""The builtin priors' text side: a tokenizer over the world's vocabulary and a small encoder.

The vocabulary is every word the world's captions and view suffixes use, then the identifiers a
personalized prior added (`m3d personalize`: each a new row of the token embedding); a prompt
with any other word is an input error that lists the vocabulary and points to real priors for
free text.
"""

from functools import cache

import torch
from jaxtyping import Float, Int
from torch import Tensor, nn

from m3d.errors import InputError, quoted, quoted_words
from m3d.world.appearance import COLORS, PATTERNS
from m3d.world.captions import VIEWS
from m3d.world.objects import OBJECTS

PAD = "<pad>"
MAX_TOKENS = 12  # "a mushroom with a blue cap, overhead view" is 9 words


@cache
def vocabulary() -> tuple[str, ...]:
    """Every word of world captions and view suffixes, after the padding token (id 0)."""
    words = ["a", "an", "with", "view", *COLORS, *OBJECTS, *PATTERNS[1:], *VIEWS]
    words += sorted({p for spec in OBJECTS.values() for p in spec.part_names} - set(words))
    return (PAD, *dict.fromkeys(words))


def words_of(prompt: str) -> list[str]:
    """The words a prompt is tokenized into: lower case, split at spaces, commas and periods."""
    return prompt.lower().replace(",", " ").replace(".", " ").split()


def tokenize(prompts: list[str], added: tuple[str, ...] = ()) -> Int[Tensor, "B L"]:
    """Token ids, padded with 0 to MAX_TOKENS; the empty prompt (unconditional) is all padding.
    `added` are the identifiers of a personalized prior, after the world's vocabulary."""
    words_known = (*vocabulary(), *added)
    index = {w: i for i, w in enumerate(words_known)}
    rows = []
    for prompt in prompts:
        words = words_of(prompt)
        unknown = list(dict.fromkeys(w for w in words if w not in index))
        if unknown:
            raise InputError(
                f"prompt {quoted(prompt)}: {quoted_words(unknown)} not in the builtin "
                f"priors' vocabulary ({' '.join(words_known[1:])}); use --prior diffusers:PATH "
                "for free text"
            )
        if len(words) > MAX_TOKENS:
            raise InputError(f"prompt {quoted(prompt)}: more than {MAX_TOKENS} words")
        rows.append([index[w] for w in words] + [0] * (MAX_TOKENS - len(words)))
    return torch.tensor(rows, dtype=torch.long)


def text_problems(width: int, heads: int, added: tuple[str, ...] = ()) -> list[str]:
    """What the text encoder cannot be built with (empty when nothing): its attention heads
    must divide its width, and each added identifier must be one new word; named as a prior's
    config names them."""
    found = [f"heads {heads} does not divide text_width {width}"] if width % heads else []
    return found + [f"tokens: {problem}" for problem in token_problems(added)]


def token_problems(added: tuple[str, ...]) -> list[str]:
    """Why these identifiers cannot be added to the vocabulary (empty when they can)."""
    found, seen = [], set(vocabulary())
    for token in added:
        if words_of(token) != [token]:
            found.append(f"{quoted(token, 20)} is not one lower-case word without , or .")
        elif token in seen:
            found.append(f"{quoted(token, 20)} is already in the vocabulary")
        seen.add(token)
    return found


class TextEncoder(nn.Module):
    """Token and position embeddings through a small transformer: (B, L, width) and a mask."""

    def __init__(
        self, width: int = 64, layers: int = 2, heads: int = 4, added: tuple[str, ...] = ()
    ) -> None:
        super().__init__()
        self.added = added  # a personalized prior's identifiers: rows after the vocabulary's
        self.tokens = nn.Embedding(len(vocabulary()) + len(added), width)
        self.positions = nn.Parameter(torch.zeros(MAX_TOKENS, width))
        layer = nn.TransformerEncoderLayer(width, heads, 2 * width, dropout=0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)

    def forward(self, ids: Int[Tensor, "B L"]) -> Float[Tensor, "B L D"]:
        x = self.tokens(ids) + self.positions
        padding = ids == 0
        padding = padding & ~padding.all(1, keepdim=True)  # keep one slot for the empty prompt
        return self.norm(self.encoder(x, src_key_padding_mask=padding))
