"""The minimal tree acceptor (MTA): a set of skeleton paths, its text forms and reference semantics.

A skeleton path is a non-empty sequence of letters. A trace (the letters an agent *enters*, in
order) satisfies an MTA iff it contains at least one of its paths as a subsequence, not
necessarily contiguous. This is the disjunction of sequenced-eventually formulas
``F(p1 & F(p2 & ...))``. Everything here is plain Python; the jittable fixed-size form lives in
:mod:`tljax.logic.encoding`.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterable

DEFAULT_MAX_DEPTH = 5
DEFAULT_MAX_PATHS = 16
EMPTY_TEXT = "false"


def is_subsequence(path: str, trace: str) -> bool:
    """Whether ``path`` occurs in ``trace`` in order, not necessarily contiguously.

    Greedy earliest matching is exact for subsequences.
    """
    letters = iter(trace)
    return all(letter in letters for letter in path)


def canonical_paths(paths: Iterable[str]) -> tuple[str, ...]:
    """Drops duplicates and every path that contains another path as a subsequence; sorts the rest.

    A path that contains another can never change the verdict: any trace holding it also holds
    the shorter one. The result is the set of minimal words of the accepted language, so two
    MTAs accept the same traces iff their canonical paths are equal.
    """
    unique = sorted(set(paths), key=lambda p: (len(p), p))
    kept: list[str] = []
    for path in unique:  # shorter first, so every possible subsumer is already kept
        if not any(is_subsequence(shorter, path) for shorter in kept):
            kept.append(path)
    return tuple(sorted(kept))


def validate_alphabet(alphabet: str) -> str:
    """Checks that ``alphabet`` is a non-empty string of distinct, non-space, non-syntax letters."""
    if not isinstance(alphabet, str) or not alphabet:
        raise ValueError(f"alphabet must be a non-empty string of letters, got {alphabet!r}")
    for position, letter in enumerate(alphabet):
        if letter.isspace() or letter in "|&()":
            raise ValueError(f"alphabet letter {letter!r} at position {position} is not allowed")
        first = alphabet.index(letter)
        if first != position:
            raise ValueError(
                f"duplicate alphabet letter {letter!r} at positions {first} and {position}"
            )
    return alphabet


@dataclasses.dataclass(frozen=True)
class MTA:
    """A set of skeleton paths over an alphabet, always held in canonical form.

    Build it with :meth:`from_paths` or :meth:`parse`; both validate and canonicalise.
    Equality compares the canonical paths and the alphabet; ``max_depth`` and ``max_paths`` are
    capacities (the sizes of the fixed encoding) and take no part in equality.

    Attributes:
        paths: canonical paths, sorted; ``()`` is the empty MTA, satisfied by no trace.
        alphabet: the letters, in the order that defines their integer indices.
        max_depth: the longest path allowed.
        max_paths: the most paths allowed (after canonicalisation).
    """

    paths: tuple[str, ...]
    alphabet: str
    max_depth: int = dataclasses.field(default=DEFAULT_MAX_DEPTH, compare=False)
    max_paths: int = dataclasses.field(default=DEFAULT_MAX_PATHS, compare=False)

    @classmethod
    def from_paths(
        cls,
        paths: Iterable[str],
        alphabet: str,
        *,
        max_depth: int = DEFAULT_MAX_DEPTH,
        max_paths: int = DEFAULT_MAX_PATHS,
    ) -> MTA:
        """Validates ``paths`` and returns their canonical MTA.

        Raises:
            ValueError: duplicate alphabet letters, an empty path, a letter outside the alphabet,
                a path longer than ``max_depth``, or more than ``max_paths`` canonical paths.
        """
        validate_alphabet(alphabet)
        if max_depth < 1 or max_paths < 1:
            raise ValueError(f"max_depth and max_paths must be >= 1, got {max_depth}, {max_paths}")
        paths = list(paths)
        for index, path in enumerate(paths):
            if not isinstance(path, str):
                raise ValueError(f"path {index} must be a string of letters, got {path!r}")
            if not path:
                raise ValueError(f"path {index} is empty; a skeleton path needs >= 1 letter")
            for position, letter in enumerate(path):
                if letter not in alphabet:
                    raise ValueError(
                        f"unknown letter {letter!r} at position {position} of path {index} "
                        f"({path!r}); alphabet is {alphabet!r}"
                    )
            if len(path) > max_depth:
                raise ValueError(
                    f"path {index} ({path!r}) has length {len(path)} > max_depth={max_depth}"
                )
        canonical = canonical_paths(paths)
        if len(canonical) > max_paths:
            raise ValueError(
                f"too many paths: {len(canonical)} after canonicalisation > max_paths={max_paths}"
            )
        return cls(paths=canonical, alphabet=alphabet, max_depth=max_depth, max_paths=max_paths)

    @classmethod
    def parse(
        cls,
        text: str,
        alphabet: str,
        *,
        max_depth: int = DEFAULT_MAX_DEPTH,
        max_paths: int = DEFAULT_MAX_PATHS,
    ) -> MTA:
        """Parses ``"adc | ade"`` or ``"F(a & F(d & F(c))) | F(b & F(e))"`` (forms may be mixed).

        Each ``|``-separated term is either a plain path (letters; spaces inside are ignored) or
        a sequenced-eventually formula ``F(x & F(y & ...))`` / ``F(x)``. ``"false"`` (or an empty
        string) is the empty MTA.

        Raises:
            ValueError: bad syntax (with the character position), or any error of
                :meth:`from_paths`.
        """
        validate_alphabet(alphabet)
        if not isinstance(text, str):
            raise ValueError(f"MTA text must be a string, got {text!r}")
        if text.strip() in ("", EMPTY_TEXT):
            return cls.from_paths([], alphabet, max_depth=max_depth, max_paths=max_paths)
        paths = []
        offset = 0
        for term in text.split("|"):
            paths.append(_parse_term(term, offset, alphabet))
            offset += len(term) + 1
        return cls.from_paths(paths, alphabet, max_depth=max_depth, max_paths=max_paths)

    def __str__(self) -> str:
        return " | ".join(self.paths) if self.paths else EMPTY_TEXT

    def to_ltl(self) -> str:
        """The sequenced-eventually form, e.g. ``F(a & F(d & F(c))) | F(b)``."""
        if not self.paths:
            return EMPTY_TEXT
        return " | ".join(_path_to_ltl(path) for path in self.paths)

    @property
    def total_length(self) -> int:
        """Sum of the canonical path lengths (the x-axis of the paper's Figure 4)."""
        return sum(len(path) for path in self.paths)

    @property
    def depth(self) -> int:
        """Length of the longest path (0 for the empty MTA)."""
        return max((len(path) for path in self.paths), default=0)

    def satisfied_by(self, trace: str) -> bool:
        """Reference semantics: whether ``trace`` contains some path as a subsequence.

        Letters of ``trace`` outside the alphabet are allowed and never advance a path.
        """
        return any(is_subsequence(path, trace) for path in self.paths)


def _path_to_ltl(path: str) -> str:
    text = f"F({path[-1]})"
    for letter in reversed(path[:-1]):
        text = f"F({letter} & {text})"
    return text


_LTL_TOKEN = re.compile(r"\s*(F\(|&|\)|[^\s&()|])")


def _parse_term(term: str, offset: int, alphabet: str) -> str:
    """Parses one disjunct; ``offset`` is its position in the whole text, for error messages."""
    stripped = term.strip()
    if not stripped:
        raise ValueError(f"bad syntax: empty term at position {offset} (stray '|'?)")
    if "(" not in stripped and "&" not in stripped and ")" not in stripped:
        return "".join(stripped.split())
    # Sequenced-eventually form: F(x & F(y & ... F(z) ...)).
    tokens: list[tuple[str, int]] = []
    position = 0
    while position < len(term):
        if term[position:].strip() == "":
            break
        match = _LTL_TOKEN.match(term, position)
        if match is None:
            raise ValueError(f"bad syntax at position {offset + position}: {term[position:]!r}")
        tokens.append((match.group(1), offset + match.start(1)))
        position = match.end()
    if tokens and tokens[0][0] != "F(" and any(token == "&" for token, _ in tokens):
        amp = next(where for token, where in tokens if token == "&")
        after = [token for token, where in tokens if where > amp]
        if not after:  # e.g. "a & | b": nothing between '&' and the '|' or the end
            end = offset + len(term)  # the "|" that ends the term, or the end of the text
            raise ValueError(f"bad syntax at position {end}: the '&' at position {amp} has "
                             "nothing after it")  # fmt: skip
        raise ValueError(
            f"bad syntax at position {amp}: '&' belongs inside F(x & F(y)); to say x then y, "
            "write the path xy"
        )
    letters: list[str] = []
    index = 0
    depth = 0

    def expect(kind: str) -> None:
        nonlocal index
        if index >= len(tokens):
            raise ValueError(f"bad syntax: expected {kind!r} at end of term {term.strip()!r}")
        token, where = tokens[index]
        if token != kind:
            raise ValueError(f"bad syntax at position {where}: expected {kind!r}, got {token!r}")
        index += 1

    while True:
        expect("F(")
        depth += 1
        if index >= len(tokens):
            raise ValueError(f"bad syntax: expected a letter at end of term {term.strip()!r}")
        token, where = tokens[index]
        if token in ("F(", "&", ")"):
            raise ValueError(f"bad syntax at position {where}: expected a letter, got {token!r}")
        letters.append(token)
        index += 1
        if index < len(tokens) and tokens[index][0] == "&":
            index += 1
            continue
        break
    for _ in range(depth):
        expect(")")
    if index != len(tokens):
        token, where = tokens[index]
        raise ValueError(f"bad syntax at position {where}: unexpected {token!r}")
    del alphabet  # letters are checked against the alphabet by MTA.from_paths
    return "".join(letters)
