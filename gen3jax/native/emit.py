"""C source of a scalar graph: one straight-line function, one ``const`` local per live node.

ABI (``Layout``): the inputs are packed into one buffer per dtype (``in[g]``, in the order of
``Layout.in_groups``), each leaf at an offset of its group's buffer, flat in C order; the outputs
likewise (``out[g]``); ``NAME_batch`` runs NAME over ``n`` such records laid end to end::

    void NAME(const void *const *in, void *const *out);
    void NAME_batch(int64_t n, const void *const *in, void *const *out);

Floats are printed as C99 hexadecimal literals (exact); NaN and infinities as ``NAN`` and
``INFINITY`` (signed; a NaN constant's payload is not kept). Integer division and remainder follow
XLA (``x / 0 = -1``, ``x % 0 = x``, no trap on ``INT_MIN / -1``); float to integer conversion rounds
toward zero, saturates and sends NaN to 0.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gen3jax.native.values import Node

C_TYPES = {"d": "double", "f": "float", "?": "_Bool", "b": "int8_t", "h": "int16_t", "i": "int32_t",
           "l": "int64_t", "q": "int64_t", "B": "uint8_t", "H": "uint16_t", "I": "uint32_t", "L": "uint64_t",
           "Q": "uint64_t"}


@dataclasses.dataclass(frozen=True)
class Slot:
    """Where one leaf lives: buffer ``group`` (an index into the layout's groups) from ``offset``."""

    group: int
    offset: int
    shape: tuple
    dtype: np.dtype

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))


@dataclasses.dataclass(frozen=True)
class Layout:
    """The packed buffers of a function's inputs and outputs."""

    in_groups: tuple
    in_slots: tuple
    out_groups: tuple
    out_slots: tuple

    @staticmethod
    def of(in_avals, out_avals) -> Layout:
        in_groups, in_slots = _pack(in_avals)
        out_groups, out_slots = _pack(out_avals)
        return Layout(in_groups, in_slots, out_groups, out_slots)

    def buffers(self, which: str, n: int | None = None) -> list:
        """Fresh zero buffers of the groups (``which`` "in" or "out"), shape (size,) or (n, size)."""
        groups = self.in_groups if which == "in" else self.out_groups
        sizes = self.group_sizes(which)
        return [np.zeros(max(k, 1) if n is None else (n, max(k, 1)), dt) for k, dt in zip(sizes, groups, strict=True)]

    def group_sizes(self, which: str) -> list:
        groups, slots = (self.in_groups, self.in_slots) if which == "in" else (self.out_groups, self.out_slots)
        sizes = [0] * len(groups)
        for s in slots:
            sizes[s.group] = max(sizes[s.group], s.offset + s.size)
        return sizes


def _pack(avals):
    groups, slots, used = [], [], {}
    for shape, dtype in avals:
        dtype = np.dtype(dtype)
        if dtype not in used:
            used[dtype] = 0
            groups.append(dtype)
        g = groups.index(dtype)
        slots.append(Slot(g, used[dtype], tuple(shape), dtype))
        used[dtype] += int(np.prod(shape, dtype=np.int64))
    return tuple(groups), tuple(slots)


def literal(v, dtype) -> str:
    """A constant as a C expression of type ``dtype`` (exact)."""
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        v = float(v)
        suffix = "f" if dtype.char == "f" else ""
        if math.isnan(v):  # the sign kept (a total-order comparison sees it), not the payload
            return "(-NAN)" if math.copysign(1.0, v) < 0 else "NAN"
        if math.isinf(v):
            return "INFINITY" if v > 0 else "(-INFINITY)"
        text = v.hex() + suffix
        return f"({text})" if v < 0 or text.startswith("-") else text
    if dtype.kind == "b":
        return "1" if v else "0"
    v = int(v)
    info = np.iinfo(dtype)
    if v == info.min and dtype.kind == "i":
        return f"(({C_TYPES[dtype.char]})({v + 1}LL - 1))"
    return f"(({C_TYPES[dtype.char]}){v}{'ULL' if dtype.kind == 'u' else 'LL'})"


FLOAT_CALLS = {"sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "exp", "exp2", "log", "log1p",
                "expm1", "sqrt", "cbrt", "tanh", "floor", "ceil"}
_BINARY = {"add": "+", "sub": "-", "mul": "*", "eq": "==", "ne": "!=", "lt": "<", "le": "<=", "gt": ">", "ge": ">="}
_TOTAL_ORDER = {"eq_to": "==", "lt_to": "<", "le_to": "<="}
_BITWISE = {"and": ("&&", "&"), "or": ("||", "|"), "xor": ("!=", "^")}


def _fn(name, dtype):
    return name + ("f" if np.dtype(dtype).char == "f" else "")


def expression(n: Node, ref) -> str:
    """The C expression of node ``n``; ``ref(value, dtype)`` spells an operand."""
    op, t = n.op, n.dtype
    a = [ref(x, _operand_dtype(n, i)) for i, x in enumerate(n.args)]
    ct = C_TYPES[t.char]
    if op in _BINARY:
        return f"{a[0]} {_BINARY[op]} {a[1]}"
    if op in _TOTAL_ORDER:
        src = _operand_dtype(n, 0)
        if src.kind == "f":
            return f"gen3jax_key_{src.char}({a[0]}) {_TOTAL_ORDER[op]} gen3jax_key_{src.char}({a[1]})"
        return f"{a[0]} {_TOTAL_ORDER[op]} {a[1]}"
    if op == "div":
        return f"{a[0]} / {a[1]}" if t.kind == "f" else f"gen3jax_div_{t.char}({a[0]}, {a[1]})"
    if op == "rem":
        return f"{_fn('fmod', t)}({a[0]}, {a[1]})" if t.kind == "f" else f"gen3jax_rem_{t.char}({a[0]}, {a[1]})"
    if op == "neg":
        return f"-{a[0]}" if t.kind == "f" else f"({ct})(0ULL - (uint64_t){a[0]})"
    if op in ("max", "min"):
        cmp = ">" if op == "max" else "<"
        nan = f"{a[0]} != {a[0]} || " if t.kind == "f" else ""
        return f"({nan}{a[0]} {cmp} {a[1]}) ? {a[0]} : {a[1]}"
    if op in FLOAT_CALLS:
        return f"{_fn(op, t)}({a[0]})"
    if op in ("pow", "atan2"):
        return f"{_fn(op, t)}({a[0]}, {a[1]})"
    if op == "rsqrt":
        return f"({ct})1 / {_fn('sqrt', t)}({a[0]})"
    if op == "abs":
        if t.kind == "f":
            return f"{_fn('fabs', t)}({a[0]})"
        return f"({a[0]} < 0 ? ({ct})(0ULL - (uint64_t){a[0]}) : {a[0]})"
    if op == "sign":
        if t.kind == "f":
            return f"{a[0]} > 0 ? ({ct})1 : {a[0]} < 0 ? ({ct})-1 : {a[0]}"
        return f"({ct})(({a[0]} > 0) - ({a[0]} < 0))"
    if op == "round":
        return f"{_fn('round' if n.param == 0 else 'nearbyint', t)}({a[0]})"
    if op in _BITWISE:
        logical, bitwise = _BITWISE[op]
        return f"{a[0]} {logical if t.kind == 'b' else bitwise} {a[1]}"
    if op == "not":
        return f"!{a[0]}" if t.kind == "b" else f"({ct})~{a[0]}"
    if op == "is_finite":
        return f"isfinite({a[0]})"
    if op == "select":
        which, cases = a[0], a[1:]
        if len(cases) == 2:
            return f"{which} ? {cases[1]} : {cases[0]}"
        text = cases[-1]
        for k in range(len(cases) - 2, -1, -1):
            text = f"({which} == {k} ? {cases[k]} : {text})"
        return text
    if op == "cvt":
        src = n.args[0].dtype if type(n.args[0]) is Node else np.dtype(np.float64)
        if t.kind == "b":
            return f"{a[0]} != 0"
        if t.kind in "iu" and src.kind == "f":
            return f"gen3jax_f2i_{t.char}((double){a[0]})"
        return f"({ct}){a[0]}"
    raise ValueError(f"no C form for node op {op!r}")


def _operand_dtype(n: Node, i: int):
    """The dtype a constant operand of ``n`` is spelled in."""
    if n.op == "select" and i == 0:
        return np.dtype(np.int32)
    if n.op in ("eq", "ne", "lt", "le", "gt", "ge", *_TOTAL_ORDER):
        other = [x for x in n.args if type(x) is Node]
        return other[0].dtype if other else np.dtype(np.float64)
    return n.dtype


def live_nodes(outputs) -> list:
    """The ids of the nodes the outputs depend on, in depth-first post-order from the outputs.

    Each value is computed just before its first use where the graph allows, which keeps few
    values live at a time (fewer spills, and a register allocator that finishes sooner than on
    the creation order, which evaluates whole arrays at a time).
    """
    order, done = [], set()
    for root in outputs:
        if type(root) is not Node or root.id in done:
            continue
        stack = [(root, False)]
        while stack:
            n, expanded = stack.pop()
            if n.id in done:
                continue
            if expanded:
                done.add(n.id)
                order.append(n.id)
                continue
            stack.append((n, True))
            for a in reversed(n.args):
                if type(a) is Node and a.id not in done:
                    stack.append((a, False))
    return order


def node_ref(layout: Layout):
    """``ref(value, dtype) -> str``: how the generated code names a value: an input node as its packed slot
    (``x{group}[offset]``), any other node as ``v{id}``, a constant as its :func:`literal` in ``dtype``."""
    offsets = [(s.group, s.offset) for s in layout.in_slots]

    def ref(v, dtype):
        if type(v) is Node:
            if v.op == "in":
                leaf, index = v.param
                g, off = offsets[leaf]
                return f"x{g}[{off + index}]"
            return f"v{v.id}"
        return literal(v, dtype)

    return ref


def source(graph, outputs, layout: Layout, name: str, live=None) -> str:
    """The whole C file: prelude, then ``void name(const void *const *in, void *const *out)``.

    ``outputs``: the flat output values (constants or plain nodes), in the order of ``layout.out_slots``;
    ``live``: :func:`live_nodes` of them, if already computed.
    """
    nodes = graph.nodes
    live = live_nodes(outputs) if live is None else live
    ref = node_ref(layout)

    lines = [PRELUDE, f"void {name}(const void *const *in, void *const *out) {{"]
    for g, dt in enumerate(layout.in_groups):
        ct = C_TYPES[dt.char]
        lines.append(f"  const {ct} *restrict x{g} = (const {ct} *)in[{g}];")
    for g, dt in enumerate(layout.out_groups):
        ct = C_TYPES[dt.char]
        lines.append(f"  {ct} *restrict y{g} = ({ct} *)out[{g}];")
    for i in live:
        n = nodes[i]
        if n.op == "in":
            continue
        lines.append(f"  const {C_TYPES[n.dtype.char]} v{i} = {expression(n, ref)};")
    k = 0
    for s in layout.out_slots:
        for j in range(s.size):
            lines.append(f"  y{s.group}[{s.offset + j}] = {ref(outputs[k], s.dtype)};")
            k += 1
    lines.append("}")
    lines += batch_loop(layout, name)
    return "\n".join(lines) + "\n"


def batch_loop(layout: Layout, name: str) -> list:
    """``void NAME_batch(int64_t n, in, out)``: NAME over n packed records (record i of group g at
    ``in[g] + i * size_g``), the loop a C one for batched throughput."""
    n_in, n_out = max(len(layout.in_groups), 1), max(len(layout.out_groups), 1)
    lines = ["", f"void {name}_batch(int64_t n, const void *const *in, void *const *out) {{",
             "  for (int64_t i = 0; i < n; i++) {", f"    const void *a[{n_in}];", f"    void *b[{n_out}];"]
    for g, (dt, size) in enumerate(zip(layout.in_groups, layout.group_sizes("in"), strict=True)):
        lines.append(f"    a[{g}] = (const {C_TYPES[dt.char]} *)in[{g}] + i * {size};")
    for g, (dt, size) in enumerate(zip(layout.out_groups, layout.group_sizes("out"), strict=True)):
        lines.append(f"    b[{g}] = ({C_TYPES[dt.char]} *)out[{g}] + i * {size};")
    lines += [f"    {name}(a, b);", "  }", "}"]
    return lines


def _int_helpers(qualifier: str = "static inline") -> str:
    out = []
    for char in "bhilBHIL":
        ct = C_TYPES[char]
        info = np.iinfo(np.dtype(char))
        lo, hi = int(info.min), int(info.max)
        lo_lit = f"(({ct})({lo + 1}LL - 1))" if lo < 0 else f"(({ct})0)"
        hi_lit = f"(({ct}){hi}{'ULL' if char in 'BHIL' else 'LL'})"
        signed = np.dtype(char).kind == "i"
        minus_one_guard = f"if (b == ({ct})-1) return ({ct})(0ULL - (uint64_t)a);" if signed else ""
        rem_guard = f"if (b == ({ct})-1) return 0;" if signed else ""
        out.append(
            f"{qualifier} {ct} gen3jax_div_{char}({ct} a, {ct} b) {{ if (b == 0) return ({ct})-1; "
            f"{minus_one_guard} return a / b; }}\n"
            f"{qualifier} {ct} gen3jax_rem_{char}({ct} a, {ct} b) {{ if (b == 0) return a; {rem_guard} "
            f"return a % b; }}\n"
            f"{qualifier} {ct} gen3jax_f2i_{char}(double x) {{ if (x != x) return 0; "
            f"if (x <= (double){lo_lit}) return {lo_lit}; if (x >= (double){hi_lit}) return {hi_lit}; "
            f"return ({ct})x; }}\n"
        )
    return "".join(out)


def helpers(qualifier: str = "static inline") -> str:
    """The helper functions the expressions call (integer division and conversion as XLA's, total-order keys),
    each declared with ``qualifier`` (CUDA adds ``__host__ __device__``). The total-order keys are a float's bits,
    the negative ones mirrored (-NaN < -inf < -0 < +0 < +NaN): XLA's TOTALORDER as integers."""
    return _int_helpers(qualifier) + (
        f"{qualifier} int64_t gen3jax_key_d(double x) {{ union {{ double f; int64_t i; }} u = {{x}}; "
        "return u.i < 0 ? u.i ^ INT64_MAX : u.i; }\n"
        f"{qualifier} int32_t gen3jax_key_f(float x) {{ union {{ float f; int32_t i; }} u = {{x}}; "
        "return u.i < 0 ? u.i ^ INT32_MAX : u.i; }\n"
    )


PRELUDE = ("/* generated by gen3jax.native from a jaxpr: do not edit */\n"
           "#include <math.h>\n#include <stdint.h>\n\n" + helpers())
