"""Count the top-level ops of a jitted function's optimized HLO: a proxy for its CPU dispatch cost.

On XLA CPU every op of the entry computation (a fusion, a ``dot``, a LAPACK custom call, a
``while``) is launched on its own and costs roughly 1-2 us whatever its size; for small
problems like a 7-joint arm that overhead, not the arithmetic, sets the latency. So the number
of top-level ops is a figure to drive down.

Counted: every instruction of the ``ENTRY`` computation of
``jax.jit(fn).lower(*args).compile().as_text()`` except the ones that cost nothing at run time:
``parameter``, ``constant``, ``tuple``, ``get-tuple-element`` and ``bitcast`` (:data:`FREE_OPS`).
Ops inside fusions, loop bodies and called computations are not counted; a ``while`` counts once.

Example::

    >>> count_top_level_ops(lambda x: jnp.sin(x) + 1.0, jnp.ones(3))
    1
"""

from __future__ import annotations

import collections
import re

import jax

FREE_OPS = frozenset({"parameter", "constant", "tuple", "get-tuple-element", "bitcast"})
"""Opcodes left out of the count: they move no data and launch nothing."""

_OPCODE = re.compile(r"([a-z][a-z0-9\-]*)\(")
_TARGET = re.compile(r'custom_call_target="([^"]+)"')
_KIND = re.compile(r"kind=(k\w+)")


def compiled_hlo_text(fn, *args, **kwargs) -> str:
    """The optimized HLO text of ``jax.jit(fn)`` compiled for ``args`` (and keyword arguments)."""
    return jax.jit(fn).lower(*args, **kwargs).compile().as_text()


def _skip_type(rest: str) -> str:
    """Drop the leading result type (``f64[7,7]{1,0}`` or a parenthesised tuple type) from an instruction."""
    if rest.startswith("("):
        depth = 0
        for i, ch in enumerate(rest):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                return rest[i + 1 :].lstrip()
        raise ValueError(f"unbalanced tuple type in HLO instruction: {rest[:80]!r}")
    return rest.split(" ", 1)[1] if " " in rest else ""


def entry_instructions(hlo_text: str) -> list[tuple[str, str]]:
    """(opcode, instruction line) for every instruction of the ENTRY computation of an HLO module text."""
    lines = hlo_text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("ENTRY")), None)
    if start is None:
        raise ValueError("no ENTRY computation in the HLO text")
    out = []
    for line in lines[start + 1 :]:
        text = line.strip()
        if text == "}":
            break
        if not text:
            continue
        if text.startswith("ROOT "):
            text = text[5:]
        if " = " not in text:
            raise ValueError(f"unexpected line in ENTRY computation: {line!r}")
        rest = _skip_type(text.split(" = ", 1)[1].lstrip())
        m = _OPCODE.match(rest)
        if m is None:
            raise ValueError(f"no opcode found in HLO instruction: {line!r}")
        out.append((m.group(1), line))
    return out


def op_breakdown_from_text(hlo_text: str) -> collections.Counter:
    """Counter of the counted top-level ops by opcode; fusions as ``fusion:kLoop`` etc.,
    custom calls as ``custom-call:<target>``."""
    counts: collections.Counter = collections.Counter()
    for opcode, line in entry_instructions(hlo_text):
        if opcode in FREE_OPS:
            continue
        key = opcode
        if opcode == "fusion" and (m := _KIND.search(line)):
            key = f"fusion:{m.group(1)}"
        elif opcode == "custom-call" and (m := _TARGET.search(line)):
            key = f"custom-call:{m.group(1)}"
        counts[key] += 1
    return counts


def op_breakdown(fn, *args, **kwargs) -> collections.Counter:
    """Counter of the top-level ops of ``jax.jit(fn)`` compiled for ``args``, by opcode."""
    return op_breakdown_from_text(compiled_hlo_text(fn, *args, **kwargs))


def count_top_level_ops(fn, *args, **kwargs) -> int:
    """Number of top-level ops (not parameter/constant/tuple/get-tuple-element/bitcast) in the
    entry computation of the compiled, optimized HLO of ``jax.jit(fn)(*args)``."""
    return sum(op_breakdown(fn, *args, **kwargs).values())
