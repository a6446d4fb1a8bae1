"""How deeply a JSON or TOML document nests, counted from its text before it is parsed.

Python's ``json`` and ``tomllib`` parse arrays and tables by recursion: a document of a few
kilobytes nested some thousands deep raises ``RecursionError`` (or worse, exhausts the stack)
instead of a parse error. No document of helixlab's nests more than a handful of levels (a
camera's ``K`` is the deepest: metadata → cameras → side → K → row), so a text nested deeper
than :data:`MAX_NESTING` is refused before any parser sees it.
"""

from __future__ import annotations

import re
from typing import Literal

#: arrays and objects (tables) inside one another, at most
MAX_NESTING = 32

# what can hold a bracket without opening anything: strings, and TOML's comments
_JSON_SKIP = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_TOML_SKIP = re.compile(
    r'"""(?:[^\\]|\\.)*?"""|\'\'\'.*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'[^\'\n]*\'|#[^\n]*',
    re.DOTALL,
)
_BRACKETS = re.compile(r"[\[\]{}]")


def nesting_depth(text: str, syntax: Literal["json", "toml"] = "json") -> int:
    """The deepest nesting of arrays and objects (JSON) or arrays, inline tables and table
    headers (TOML) in ``text``; brackets in strings and comments do not count.

    Examples
    --------
    >>> nesting_depth('{"K": [[900, 0, 320], [0, 900, 240]], "label": "[[[["}')
    3
    >>> nesting_depth('[cam_0]  # [[[\\nsize = [640, 480]', syntax="toml")
    1
    >>> nesting_depth("[" * 5000 + "]" * 5000)
    5000
    """
    bare = (_JSON_SKIP if syntax == "json" else _TOML_SKIP).sub("", text)
    depth = deepest = 0
    for bracket in _BRACKETS.finditer(bare):
        if bracket.group() in "[{":
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


def check_nesting(text: str, what: str, syntax: Literal["json", "toml"] = "json") -> None:
    """Refuse ``text`` nested deeper than :data:`MAX_NESTING` with a ValueError naming
    ``what`` and both figures.

    Examples
    --------
    >>> check_nesting("[" * 40 + "]" * 40, "metadata")
    Traceback (most recent call last):
    ...
    ValueError: metadata is nested 40 deep, more than the 32 levels any document here needs
    """
    depth = nesting_depth(text, syntax)
    if depth > MAX_NESTING:
        raise ValueError(
            f"{what} is nested {depth} deep, more than the {MAX_NESTING} levels any document "
            "here needs"
        )
