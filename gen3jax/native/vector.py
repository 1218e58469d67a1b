"""C source of the batched form: the same straight-line code on SIMD vectors of W states at once.

For a graph of one float dtype whose operations are arithmetic or float functions (the dynamics),
``NAME_vbatch(n, in, out)`` runs W records per iteration (W = vector width / element size: AVX-512
8 doubles, AVX 4): every local is a GCC/Clang vector (``vector_size``), ``+ - * /`` and negation are
vector instructions, the other operations (``sin``, ``sqrt``, ``max`` ...) go lane by lane through the
scalar C expression, so every lane computes exactly what the scalar function computes. It handles
``n - n % W`` records; the caller runs the rest through ``NAME_batch``. Records are laid out as for
``NAME_batch`` (:mod:`gen3jax.native.emit`): lanes are gathered from and scattered to them.
"""

from __future__ import annotations

from gen3jax.native import emit
from gen3jax.native.values import Node

VECTOR_OPERATORS = {"add": "+", "sub": "-", "mul": "*", "div": "/"}
LANE_OPS = frozenset({"max", "min", "pow", "atan2", "rem", "rsqrt", "abs", "sign", "round", *emit.FLOAT_CALLS})
"""Operations a vectorised graph may hold beside the vector operators (lane by lane)."""


class _Lane:
    """A stand-in operand of a lane helper: the C text of one lane."""

    def __init__(self, text):
        self.text = text


def vectorizable(graph, live, layout: emit.Layout) -> bool:
    """Whether the batched vector form applies: one float dtype throughout, supported operations only."""
    if len(layout.in_groups) != 1 or len(layout.out_groups) != 1:
        return False
    dtype = layout.in_groups[0]
    if dtype.kind != "f" or layout.out_groups[0] != dtype:
        return False
    for i in live:
        n = graph.nodes[i]
        if n.dtype != dtype or not (n.op in VECTOR_OPERATORS or n.op in LANE_OPS or n.op in ("in", "neg")):
            return False
        if any(type(a) is Node and a.dtype != dtype for a in n.args):
            return False
    return True


def lanes_for(dtype, processor: str) -> int:
    """SIMD lanes of ``dtype``: 64-byte vectors with AVX-512, 32 with AVX, else 16."""
    flags = set(processor.replace(";", " ").split())
    width = 64 if "avx512f" in flags else 32 if "avx" in flags else 16
    return width // dtype.itemsize


def batch_source(graph, outputs, layout: emit.Layout, name: str, live, lanes: int) -> str:
    """``void NAME_vbatch(int64_t n, const void *const *in, void *const *out)`` (module docstring)."""
    dtype = layout.in_groups[0]
    ct = emit.C_TYPES[dtype.char]
    in_size, out_size = layout.group_sizes("in")[0], layout.group_sizes("out")[0]
    nodes = graph.nodes
    helpers, lines = {}, []

    def vconst(v):
        return f"(({emit.literal(v, dtype)}) - (V){{0}})"  # c - 0 keeps -0.0 and NaN

    def ref(v):
        if type(v) is Node:
            return f"x{v.param[1] + layout.in_slots[v.param[0]].offset}" if v.op == "in" else f"v{v.id}"
        return emit.literal(v, dtype)

    def helper(n: Node) -> str:
        key = (n.op, n.param, len(n.args))
        if key not in helpers:
            fake = Node(-1, n.op, tuple(_Lane(f"{c}[l]") for c in "abc"[: len(n.args)]), dtype, n.param)
            expr = emit.expression(fake, lambda a, _dt: a.text)
            params = ", ".join(f"V {c}" for c in "abc"[: len(n.args)])
            fname = f"vl_{n.op}_{len(helpers)}"
            helpers[key] = fname
            lines.append(f"static inline V {fname}({params}) {{ V r; for (int l = 0; l < {lanes}; l++) "
                         f"r[l] = {expr}; return r; }}")
        return helpers[key]

    body, used_inputs = [], set()
    for i in live:
        n = nodes[i]
        if n.op == "in":
            used_inputs.add(n.param[1] + layout.in_slots[n.param[0]].offset)
            continue
        if n.op in VECTOR_OPERATORS:
            a, b = (ref(x) for x in n.args)
            body.append(f"    const V v{i} = {a} {VECTOR_OPERATORS[n.op]} {b};")
        elif n.op == "neg":
            body.append(f"    const V v{i} = -{ref(n.args[0])};")
        else:
            args = ", ".join(ref(x) if type(x) is Node else vconst(x) for x in n.args)
            body.append(f"    const V v{i} = {helper(n)}({args});")
    loads = [f"    const V x{k} = {{{', '.join(f'x[(i + {l}) * {in_size} + {k}]' for l in range(lanes))}}};"
             for k in sorted(used_inputs)]
    stores = []
    for k, v in enumerate(outputs):
        value = ref(v) if type(v) is Node else emit.literal(v, dtype)
        for l in range(lanes):
            lane = f"{value}[{l}]" if type(v) is Node else value
            stores.append(f"    y[(i + {l}) * {out_size} + {k}] = {lane};")
    return "\n".join([
        emit.PRELUDE, f"typedef {ct} V __attribute__((vector_size({lanes * dtype.itemsize})));", *lines,
        f"void {name}_vbatch(int64_t n, const void *const *in, void *const *out) {{",
        f"  const {ct} *restrict x = (const {ct} *)in[0];", f"  {ct} *restrict y = ({ct} *)out[0];",
        f"  for (int64_t i = 0; i + {lanes} <= n; i += {lanes}) {{", *loads, *body, *stores, "  }", "}", "",
    ])
