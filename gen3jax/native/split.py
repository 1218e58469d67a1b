"""Large functions as several C files: parts of the statement order, compiled side by side.

The C compiler's time grows faster than the length of one function (forward_dynamics, 15k
statements: 2.3 s at ``-Os``; its Jacobian, 140k: 82 s), so a function longer than
:data:`SPLIT_ABOVE` statements is cut, in the depth-first order of
:func:`gen3jax.native.emit.live_nodes`, into parts of :data:`PART_NODES` (the Jacobian: 22 s to
compile on 2 cores, its call 54 against 43 us as one function: values crossing parts go through
memory).

Part p is ``void NAME_part<p>(in, out, work)`` in its own file: it reads the values of earlier
parts it needs from a work array (one per C type, on the main function's stack), each just before
the first statement that uses it (reading them all at its start made the code twice as slow: the
compiler kept them all live), stores the values later parts need (a slot is reused once its last
reader has run) and writes the outputs it computes. The main function ``NAME`` allocates the work
arrays and calls the parts in order; its ABI is that of the single-file form. The files are one
string, separated by :data:`FILE_MARK`, so that the cache key is one hash;
:func:`gen3jax.native.compiler.compile_library` compiles them in parallel and links them.
"""

from __future__ import annotations

from gen3jax.native import emit
from gen3jax.native.compiler import FILE_MARK
from gen3jax.native.values import Node

SPLIT_ABOVE = 40_000
"""Functions longer than this (statements) are split; shorter ones run fastest as one function."""
PART_NODES = 15_000
"""Statements per part (2-3 s of ``-Os`` each)."""


def split_source(graph, outputs, layout: emit.Layout, name: str, live) -> str:
    """The files of a function longer than :data:`SPLIT_ABOVE` statements (module docstring)."""
    nodes = graph.nodes
    offsets = [(s.group, s.offset) for s in layout.in_slots]
    body = [i for i in live if nodes[i].op != "in"]
    parts = [body[k : k + PART_NODES] for k in range(0, len(body), PART_NODES)]
    part_of = {i: p for p, ids in enumerate(parts) for i in ids}
    last = {}
    for p, ids in enumerate(parts):
        for i in ids:
            for a in nodes[i].args:
                if type(a) is Node and a.op != "in" and part_of[a.id] != p:
                    last[a.id] = max(last.get(a.id, -1), p)
    out_at = {}  # node id -> [(group, index)] of the outputs it is
    k = 0
    for s in layout.out_slots:
        for j in range(s.size):
            v = outputs[k]
            if type(v) is Node and v.op != "in":
                out_at.setdefault(v.id, []).append((s.group, s.offset + j))
            k += 1
    kinds = sorted({nodes[i].dtype.char for i in last})
    work_index = {c: w for w, c in enumerate(kinds)}
    slots, free, size = {}, {c: [] for c in kinds}, dict.fromkeys(kinds, 0)
    readers = {}  # part -> values whose last reader it is
    for i, p in last.items():
        readers.setdefault(p, []).append(i)
    for p, ids in enumerate(parts):
        for q in range(p):  # slots whose last reader ran before part p
            for i in readers.pop(q, []):
                free[nodes[i].dtype.char].append(slots[i])
        for i in ids:
            if i in last:
                c = nodes[i].dtype.char
                slots[i] = free[c].pop() if free[c] else size[c]
                size[c] = max(size[c], slots[i] + 1)

    def ref(v, dtype):
        if type(v) is Node:
            if v.op == "in":
                g, off = offsets[v.param[0]]
                return f"x{g}[{off + v.param[1]}]"
            return f"v{v.id}"
        return emit.literal(v, dtype)

    files = [_main(layout, name, len(parts), kinds, size, outputs, ref)]
    for p, ids in enumerate(parts):
        lines = [emit.PRELUDE, f"void {name}_part{p}(const void *const *in, void *const *out, void *const *work) {{"]
        lines += _pointers(layout)
        for w, c in enumerate(kinds):
            lines.append(f"  {emit.C_TYPES[c]} *restrict w{w} = ({emit.C_TYPES[c]} *)work[{w}];")
        loaded = set()
        for i in ids:
            n = nodes[i]
            for a in n.args:  # an earlier part's value, read from its slot just before its first use here
                if type(a) is Node and a.op != "in" and part_of[a.id] != p and a.id not in loaded:
                    loaded.add(a.id)
                    c = a.dtype.char
                    lines.append(f"  const {emit.C_TYPES[c]} v{a.id} = w{work_index[c]}[{slots[a.id]}];")
            lines.append(f"  const {emit.C_TYPES[n.dtype.char]} v{i} = {emit.expression(n, ref)};")
            if i in slots:
                lines.append(f"  w{work_index[n.dtype.char]}[{slots[i]}] = v{i};")
            for g, j in out_at.get(i, ()):
                lines.append(f"  y{g}[{j}] = v{i};")
        lines.append("}")
        files.append("\n".join(lines) + "\n")
    return FILE_MARK.join(files)


def _pointers(layout: emit.Layout) -> list:
    lines = []
    for g, dt in enumerate(layout.in_groups):
        ct = emit.C_TYPES[dt.char]
        lines.append(f"  const {ct} *restrict x{g} = (const {ct} *)in[{g}];")
    for g, dt in enumerate(layout.out_groups):
        ct = emit.C_TYPES[dt.char]
        lines.append(f"  {ct} *restrict y{g} = ({ct} *)out[{g}];")
    return lines


def _main(layout: emit.Layout, name: str, n_parts: int, kinds, size, outputs, ref) -> str:
    signature = "(const void *const *in, void *const *out, void *const *work)"
    lines = [emit.PRELUDE, *[f"void {name}_part{p}{signature};" for p in range(n_parts)],
             f"void {name}(const void *const *in, void *const *out) {{"]
    lines += _pointers(layout)
    for w, c in enumerate(kinds):
        lines.append(f"  {emit.C_TYPES[c]} w{w}[{max(size[c], 1)}];")
    names = ", ".join(f"w{w}" for w in range(len(kinds))) or "0"
    lines.append(f"  void *const work[{max(len(kinds), 1)}] = {{{names}}};")
    lines += [f"  {name}_part{p}(in, out, work);" for p in range(n_parts)]
    k = 0
    for s in layout.out_slots:  # the outputs no part computes: constants and inputs
        for j in range(s.size):
            v = outputs[k]
            if not (type(v) is Node and v.op != "in"):
                lines.append(f"  y{s.group}[{s.offset + j}] = {ref(v, s.dtype)};")
            k += 1
    lines.append("}")
    lines += emit.batch_loop(layout, name)
    return "\n".join(lines) + "\n"
