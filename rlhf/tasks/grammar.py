"""A small weighted context-free grammar: one rule table, used both to sample and to recognise.

The embedded task needs two things from its language: draw sentences from it (to build corpora and prompts) and
decide exactly whether a model's output belongs to it (to measure grammaticality and to catch reward hacking
such as "great great great ."). Both read the same :class:`Grammar`, so anything the sampler emits the
recogniser accepts; a second, hand-kept copy of the language would drift.

Conventions:

* A rule table maps a nonterminal to a list of ``(expansion, weight)`` pairs; an expansion is a tuple of
  symbols and may be empty (epsilon).
* A symbol is a nonterminal iff it is a key of the table; every other symbol is a terminal (a token).
* Weights are relative (they need not sum to one) and must be positive.

The recogniser is a memoised top-down parser: ``ends(A, i)`` is the set of positions ``j`` such that ``A``
derives ``tokens[i:j]``. Memoising on ``(A, i)`` makes it polynomial (packrat-style, but returning all end
positions, so it is exact for ambiguous grammars too, unlike PEG). Top-down parsing loops on left recursion,
so the constructor rejects left-recursive tables; the task's grammar has none. For speed, expansions are
indexed by the terminals they can start with (FIRST sets), so at each position only rules that can match the
next token are tried.
"""

from __future__ import annotations

import bisect
import itertools
import random
from collections.abc import Iterable, Mapping, Sequence
from types import MappingProxyType

Expansion = tuple[str, ...]
Rules = Mapping[str, Sequence[tuple[Expansion, float]]]


class Grammar:
    """An immutable weighted CFG with a sampler and an exact recogniser over the same rules.

    Args:
        rules: nonterminal -> list of (expansion tuple, positive weight).

    Raises:
        ValueError: a nonterminal has no expansions or a non-positive weight, a nonterminal cannot derive
            any finite token string (sampling would not terminate), or the table is left-recursive (the
            top-down recogniser would not terminate).
    """

    def __init__(self, rules: Rules) -> None:
        frozen: dict[str, tuple[tuple[Expansion, float], ...]] = {}
        for lhs, alternatives in rules.items():
            alts = tuple((tuple(expansion), float(weight)) for expansion, weight in alternatives)
            if not alts:
                raise ValueError(f"nonterminal {lhs!r} has no expansions")
            for expansion, weight in alts:
                if not weight > 0:
                    raise ValueError(f"rule {lhs} -> {' '.join(expansion)!r} has weight {weight}; must be > 0")
            frozen[lhs] = alts
        self._rules: Mapping[str, tuple[tuple[Expansion, float], ...]] = MappingProxyType(frozen)
        self._terminals = frozenset(
            sym for alts in frozen.values() for expansion, _ in alts for sym in expansion if sym not in frozen
        )
        # Sampling tables: expansions and cumulative weights per nonterminal, so a draw is one bisect.
        self._choices: dict[str, tuple[tuple[Expansion, ...], tuple[float, ...]]] = {
            lhs: (tuple(e for e, _ in alts), tuple(itertools.accumulate(w for _, w in alts)))
            for lhs, alts in frozen.items()
        }
        self._check_productive()
        self._nullable = self._compute_nullable()
        self._check_no_left_recursion()
        first = self._compute_first()
        # Recogniser index: per nonterminal, token -> non-nullable expansions that can start with it, plus the
        # nullable expansions, which must always be tried (they can match without consuming the token).
        self._by_first: dict[str, dict[str, tuple[Expansion, ...]]] = {}
        self._nullable_alts: dict[str, tuple[Expansion, ...]] = {}
        for lhs, alts in frozen.items():
            index: dict[str, list[Expansion]] = {}
            nullable_alts: list[Expansion] = []
            for expansion, _ in alts:
                if self._seq_nullable(expansion):
                    nullable_alts.append(expansion)
                    continue
                for tok in self._seq_first(expansion, first):
                    index.setdefault(tok, []).append(expansion)
            self._by_first[lhs] = {tok: tuple(exps) for tok, exps in index.items()}
            self._nullable_alts[lhs] = tuple(nullable_alts)

    # ----------------------------------------------------------------------------------------- inspection
    @property
    def rules(self) -> Mapping[str, tuple[tuple[Expansion, float], ...]]:
        """The (read-only) rule table."""
        return self._rules

    @property
    def nonterminals(self) -> frozenset[str]:
        """All nonterminal symbols (the table's keys)."""
        return frozenset(self._rules)

    @property
    def terminals(self) -> frozenset[str]:
        """Every token that occurs in some expansion: the grammar's vocabulary."""
        return self._terminals

    def is_nonterminal(self, symbol: str) -> bool:
        """Whether ``symbol`` is a key of the rule table."""
        return symbol in self._rules

    # ------------------------------------------------------------------------------------------- sampling
    def choose(self, symbol: str, rng: random.Random) -> Expansion:
        """Draw one expansion of ``symbol`` with probability proportional to its weight."""
        expansions, cum = self._choices[symbol]
        # Same draw as rng.choices(expansions, cum_weights=cum), without its per-call overhead.
        return expansions[bisect.bisect_right(cum, rng.random() * cum[-1], 0, len(cum) - 1)]

    def sample(self, symbol: str, rng: random.Random) -> list[str]:
        """Sample a token list derived from ``symbol`` (a terminal samples itself).

        Deterministic given the state of ``rng``: the same seed gives the same tokens on any platform.
        """
        out: list[str] = []
        self._sample_into(symbol, rng, out)
        return out

    def _sample_into(self, symbol: str, rng: random.Random, out: list[str]) -> None:
        if symbol not in self._rules:
            out.append(symbol)
            return
        for sym in self.choose(symbol, rng):
            self._sample_into(sym, rng, out)

    # ---------------------------------------------------------------------------------------- recognition
    def derives(self, symbol: str, tokens: Sequence[str]) -> bool:
        """Whether ``symbol`` derives exactly ``tokens`` (the whole sequence)."""
        tokens = tuple(tokens)
        return len(tokens) in self.ends(symbol, tokens, 0)

    def ends(self, symbol: str, tokens: Sequence[str], start: int = 0) -> frozenset[int]:
        """All ``j`` such that ``symbol`` derives ``tokens[start:j]``; empty if none.

        This is the recogniser's core, exposed so callers can test prefixes or concatenations.
        """
        toks = tuple(tokens)
        if symbol not in self._rules:
            return frozenset({start + 1}) if start < len(toks) and toks[start] == symbol else frozenset()
        # Any out-of-vocabulary token can never be matched; skipping the parse makes word salad cheap.
        if not self._terminals.issuperset(toks[start:]):
            # A derivation may still stop before the unknown token, so only trim the search, don't bail out.
            cut = next(i for i in range(start, len(toks)) if toks[i] not in self._terminals)
            toks = toks[:cut]
        memo: dict[tuple[str, int], frozenset[int]] = {}
        return self._nt_ends(symbol, start, toks, memo)

    def _nt_ends(
        self, lhs: str, pos: int, toks: tuple[str, ...], memo: dict[tuple[str, int], frozenset[int]]
    ) -> frozenset[int]:
        key = (lhs, pos)
        cached = memo.get(key)
        if cached is not None:
            return cached
        rules = self._rules
        n = len(toks)
        candidates = self._by_first[lhs].get(toks[pos], ()) if pos < n else ()
        result: set[int] = set()
        for expansion in itertools.chain(candidates, self._nullable_alts[lhs]):
            positions: set[int] | frozenset[int] = {pos}
            for sym in expansion:
                nxt: set[int] = set()
                if sym in rules:
                    for p in positions:
                        nxt |= self._nt_ends(sym, p, toks, memo)
                else:
                    for p in positions:
                        if p < n and toks[p] == sym:
                            nxt.add(p + 1)
                positions = nxt
                if not positions:
                    break
            result |= positions
        frozen = frozenset(result)
        memo[key] = frozen
        return frozen

    # ------------------------------------------------------------------------------------ finite analysis
    def language(self, symbol: str, limit: int = 100_000) -> set[Expansion]:
        """Every token tuple ``symbol`` derives, for a non-recursive ``symbol`` with a small language.

        Raises:
            ValueError: the language has more than ``limit`` strings, or ``symbol`` is recursive.
        """
        memo: dict[str, frozenset[Expansion]] = {}

        def lang(sym: str, stack: frozenset[str]) -> frozenset[Expansion]:
            if sym not in self._rules:
                return frozenset({(sym,)})
            if sym in memo:
                return memo[sym]
            if sym in stack:
                raise ValueError(f"{sym!r} is recursive; its language is infinite")
            out: set[Expansion] = set()
            for expansion, _ in self._rules[sym]:
                partial: set[Expansion] = {()}
                for part in expansion:
                    partial = {a + b for a in partial for b in lang(part, stack | {sym})}
                    if len(partial) > limit:
                        raise ValueError(f"language of {symbol!r} exceeds {limit} strings")
                out |= partial
                if len(out) > limit:
                    raise ValueError(f"language of {symbol!r} exceeds {limit} strings")
            memo[sym] = frozenset(out)
            return memo[sym]

        return set(lang(symbol, frozenset()))

    def length_range(self, symbol: str) -> tuple[int, int]:
        """(shortest, longest) token length ``symbol`` derives; for non-recursive symbols.

        Raises:
            ValueError: ``symbol`` is recursive (its longest derivation is unbounded).
        """
        memo: dict[str, tuple[int, int]] = {}

        def rng_of(sym: str, stack: frozenset[str]) -> tuple[int, int]:
            if sym not in self._rules:
                return (1, 1)
            if sym in memo:
                return memo[sym]
            if sym in stack:
                raise ValueError(f"{sym!r} is recursive; its length is unbounded")
            spans = [
                [rng_of(part, stack | {sym}) for part in expansion] for expansion, _ in self._rules[sym]
            ]
            memo[sym] = (
                min(sum(lo for lo, _ in span) for span in spans),
                max(sum(hi for _, hi in span) for span in spans),
            )
            return memo[sym]

        return rng_of(symbol, frozenset())

    # ---------------------------------------------------------------------------------------- validation
    def _check_productive(self) -> None:
        # Fixed point: a nonterminal is productive once one expansion has only terminals/productive symbols.
        productive: set[str] = set()
        changed = True
        while changed:
            changed = False
            for lhs, alts in self._rules.items():
                if lhs in productive:
                    continue
                if any(all(s not in self._rules or s in productive for s in e) for e, _ in alts):
                    productive.add(lhs)
                    changed = True
        dead = sorted(set(self._rules) - productive)
        if dead:
            raise ValueError(f"nonterminals derive no finite string (sampling would not stop): {dead}")

    def _compute_nullable(self) -> frozenset[str]:
        nullable: set[str] = set()
        changed = True
        while changed:
            changed = False
            for lhs, alts in self._rules.items():
                if lhs not in nullable and any(all(s in nullable for s in e) for e, _ in alts):
                    nullable.add(lhs)
                    changed = True
        return frozenset(nullable)

    def _seq_nullable(self, expansion: Iterable[str]) -> bool:
        return all(sym in self._nullable for sym in expansion)

    def _left_corners(self, lhs: str) -> set[str]:
        """Nonterminals that can start an expansion of ``lhs`` (those after a nullable prefix included)."""
        corners: set[str] = set()
        for expansion, _ in self._rules[lhs]:
            for sym in expansion:
                if sym in self._rules:
                    corners.add(sym)
                if sym not in self._nullable:
                    break
        return corners

    def _check_no_left_recursion(self) -> None:
        graph = {lhs: self._left_corners(lhs) for lhs in self._rules}
        state: dict[str, int] = {}  # 1 = on the DFS stack, 2 = finished

        def visit(node: str, path: list[str]) -> None:
            state[node] = 1
            for nxt in sorted(graph[node]):
                if state.get(nxt) == 1:
                    cycle = path[path.index(nxt) :] + [nxt] if nxt in path else [node, nxt]
                    raise ValueError(f"left recursion (top-down parsing would loop): {' -> '.join(cycle)}")
                if nxt not in state:
                    visit(nxt, path + [nxt])
            state[node] = 2

        for lhs in sorted(graph):
            if lhs not in state:
                visit(lhs, [lhs])

    def _compute_first(self) -> dict[str, frozenset[str]]:
        first: dict[str, set[str]] = {lhs: set() for lhs in self._rules}
        changed = True
        while changed:
            changed = False
            for lhs, alts in self._rules.items():
                before = len(first[lhs])
                for expansion, _ in alts:
                    first[lhs] |= self._seq_first(expansion, first)
                changed |= len(first[lhs]) != before
        return {lhs: frozenset(toks) for lhs, toks in first.items()}

    def _seq_first(self, expansion: Iterable[str], first: Mapping[str, Iterable[str]]) -> set[str]:
        """Terminals that can begin a string derived from the symbol sequence ``expansion``."""
        out: set[str] = set()
        for sym in expansion:
            if sym not in self._rules:
                out.add(sym)
                break
            out |= set(first[sym])
            if sym not in self._nullable:
                break
        return out


def rules_from_spec(spec: Mapping[str, Sequence[str | tuple[str, float]]]) -> dict[str, list[tuple[Expansion, float]]]:
    """Build a rule table from a compact spec: each alternative is ``"a B c"`` (weight 1) or ``("a B c", w)``.

    Symbols are separated by whitespace; ``""`` is the empty expansion. This keeps a hand-written grammar
    readable without changing the table format :class:`Grammar` takes.
    """
    rules: dict[str, list[tuple[Expansion, float]]] = {}
    for lhs, alternatives in spec.items():
        rules[lhs] = [
            (tuple(alt.split()), 1.0) if isinstance(alt, str) else (tuple(alt[0].split()), float(alt[1]))
            for alt in alternatives
        ]
    return rules
