"""The scalar operations of the graph: their constant folding (NumPy, exact in the dtype) and simplification.

Operation names (a node's ``op``): ``add sub mul div rem neg max min pow atan2`` and the unary
``sin cos tan asin acos atan sinh cosh exp exp2 log log1p expm1 sqrt rsqrt cbrt tanh abs sign floor
ceil round`` (float; ``param`` of round: 0 half away from zero, 1 half to even); the comparisons
``eq ne lt le gt ge`` (result bool) and the total-order ones ``eq_to lt_to le_to`` (XLA's TOTALORDER:
floats ordered by their bits, -NaN < -inf < ... < -0 < +0 < ... < +inf < +NaN, a NaN equal to itself;
integers as ``eq lt le``); ``and or xor not`` (bool or integer); ``select`` (``args[0]``
the case index, bool or integer, then the cases); ``is_finite``; ``cvt`` (to the node's dtype);
``in`` (an input element, ``param`` = (leaf, flat index)). Integer semantics are XLA's: C
division truncates, ``x / 0 = -1`` and ``x % 0 = x``; float to integer rounds toward zero,
saturates and sends NaN to 0.
"""

from __future__ import annotations

import numpy as np

from gen3jax.native.values import Node

UNARY_FLOAT = ("sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "exp", "exp2", "log", "log1p", "expm1",
               "sqrt", "rsqrt", "cbrt", "tanh", "abs", "sign", "floor", "ceil", "round")
TOTAL_ORDER = ("eq_to", "lt_to", "le_to")
COMPARISONS = ("eq", "ne", "lt", "le", "gt", "ge", *TOTAL_ORDER)
COMMUTATIVE = frozenset({"add", "mul", "max", "min", "eq", "ne", "and", "or", "xor", "eq_to"})
PROPAGATES_NAN = frozenset({"add", "sub", "mul", "div", "rem", "neg", "max", "min", "atan2", *UNARY_FLOAT})
"""Float operations whose result is NaN when an operand is (tainted operands keep their poison)."""


def _round(x, method):
    if method == 1:
        return np.rint(x)
    t = np.trunc(x)
    return t + np.where(np.abs(x - t) >= 0.5, np.sign(x), 0.0).astype(x.dtype)


def _int_div(a, b):
    safe = np.where(b == 0, 1, b)
    q = np.abs(a) // np.abs(safe) * np.sign(a) * np.sign(safe)
    return np.where(b == 0, -1, q).astype(a.dtype)


def _int_rem(a, b):
    safe = np.where(b == 0, 1, b)
    return np.where(b == 0, a, a - _int_div(a, safe) * safe).astype(a.dtype)


def _to_int(x, dtype):
    info = np.iinfo(dtype)
    t = np.trunc(np.where(np.isnan(x), 0.0, x))
    return np.clip(t, float(info.min), float(info.max)).astype(dtype)


def total_order_key(x) -> np.ndarray:
    """Integers ordered as XLA's TOTALORDER orders ``x`` (a float's bits, the negative ones mirrored);
    an integer or bool array as it is."""
    x = np.asarray(x)
    if x.dtype.kind != "f":
        return x
    bits = x.view(np.dtype(f"i{x.dtype.itemsize}"))
    return np.where(bits < 0, bits ^ np.iinfo(bits.dtype).max, bits)


def _total(compare):
    return lambda a, b: compare(total_order_key(a), total_order_key(b))


FLOAT_FUNCS = {
    "add": np.add, "sub": np.subtract, "mul": np.multiply, "div": np.divide, "rem": np.fmod, "neg": np.negative,
    "max": np.maximum, "min": np.minimum, "pow": np.power, "atan2": np.arctan2, "sin": np.sin, "cos": np.cos,
    "tan": np.tan, "asin": np.arcsin, "acos": np.arccos, "atan": np.arctan, "sinh": np.sinh, "cosh": np.cosh,
    "exp": np.exp, "exp2": np.exp2, "log": np.log, "log1p": np.log1p, "expm1": np.expm1, "sqrt": np.sqrt,
    "rsqrt": lambda x: np.reciprocal(np.sqrt(x)), "cbrt": np.cbrt, "tanh": np.tanh, "abs": np.abs, "sign": np.sign,
    "floor": np.floor, "ceil": np.ceil,
}
INT_FUNCS = {
    "add": np.add, "sub": np.subtract, "mul": np.multiply, "div": _int_div, "rem": _int_rem, "neg": np.negative,
    "max": np.maximum, "min": np.minimum, "abs": np.abs, "sign": np.sign,
    "and": np.bitwise_and, "or": np.bitwise_or, "xor": np.bitwise_xor, "not": np.invert,
}
BOOL_FUNCS = {"and": np.logical_and, "or": np.logical_or, "xor": np.logical_xor, "not": np.logical_not,
              "max": np.logical_or, "min": np.logical_and}
COMPARE_FUNCS = {"eq": np.equal, "ne": np.not_equal, "lt": np.less, "le": np.less_equal, "gt": np.greater,
                 "ge": np.greater_equal, "eq_to": _total(np.equal), "lt_to": _total(np.less),
                 "le_to": _total(np.less_equal)}


def fold_arrays(op: str, dtype, args, param=None) -> np.ndarray:
    """``op`` on NumPy arrays (each of its own operand dtype), result of dtype ``dtype`` (IEEE, XLA semantics)."""
    with np.errstate(all="ignore"):
        if op in COMPARE_FUNCS:
            return COMPARE_FUNCS[op](*args)
        if op == "select":
            which, cases = args[0], args[1:]
            return np.choose(which.astype(np.int64), [np.asarray(c, dtype) for c in cases])
        if op == "is_finite":
            return np.isfinite(args[0])
        if op == "cvt":
            x = args[0]
            if dtype.kind in "iu" and x.dtype.kind == "f":
                return _to_int(x, dtype)
            if dtype.kind == "b":
                return x != 0
            return x.astype(dtype)
        if op == "round":
            return _round(args[0], param)
        table = FLOAT_FUNCS if dtype.kind == "f" else BOOL_FUNCS if dtype.kind == "b" else INT_FUNCS
        fn = table.get(op)
        if fn is None:
            raise ValueError(f"no constant folding for {op} on {dtype}")
        return np.asarray(fn(*args), dtype)


def _operand(v, dtype):
    """A constant operand as a 0-d array: floats in ``dtype`` when it is a float type, else by Python type."""
    if type(v) is bool:
        return np.asarray(v, np.bool_)
    if type(v) is int:
        return np.asarray(v, dtype if dtype.kind in "iu" else np.int64)
    return np.asarray(v, dtype if dtype.kind == "f" else np.float64)


def fold(op: str, dtype, args, param=None):
    """``op`` on constant operands, a Python constant of ``dtype``."""
    if dtype.char == "d" and op in ("add", "sub", "mul") and type(args[0]) is float and type(args[1]) is float:
        a, b = args
        return a + b if op == "add" else a - b if op == "sub" else a * b  # exact IEEE double arithmetic
    if op == "select":
        return args[1 + int(args[0])]
    operand_dtype = dtype if op not in COMPARE_FUNCS and op != "is_finite" else np.dtype(np.float64)
    out = fold_arrays(op, dtype, [_operand(a, operand_dtype) for a in args], param)
    return out.item()


def _const_second(graph, op, dtype, a, b):
    """``op(a, b)`` for a node ``a`` and a constant ``b``: ``(value, dropped)``."""
    if (op == "mul" or op == "div") and a.op == "neg" and dtype.kind == "f":  # (-x) * c = x * (-c), exactly
        return _const_second(graph, op, dtype, a.args[0], -b)
    if op == "add" or op == "sub":
        if b == 0 and type(b) is not bool:
            return a, None
    elif op == "mul":
        if type(b) is not bool:
            if b == 1:
                return a, None
            if b == -1:
                return _unary(graph, "neg", dtype, a, None)
            if b == 0:
                return (0.0, a) if dtype.kind == "f" else (0, None)
    elif op == "div":
        if type(b) is not bool:
            if b == 1:
                return a, None
            if b == -1:
                return _unary(graph, "neg", dtype, a, None)
    elif op == "and" and dtype.kind == "b":
        return (a, None) if b is True else (False, None) if b is False else (graph.node(op, dtype, (a, b)), None)
    elif op == "or" and dtype.kind == "b":
        return (a, None) if b is False else (True, None) if b is True else (graph.node(op, dtype, (a, b)), None)
    return graph.node(op, dtype, (a, b)), None


def _unary(graph, op, dtype, a, param):
    if (op == "neg" or op == "not") and a.op == op:
        return a.args[0], None
    return graph.node(op, dtype, (a,), param), None


def simplify(graph, op: str, dtype, args: tuple, param):
    """``(value, dropped)``: the folded or new value of ``op(args)``; ``dropped`` a node whose NaN the
    value must still carry (``x * 0``, ``x - x``), else None. Operands are constants or nodes."""
    n = len(args)
    if n == 2 and param is None:
        a, b = args
        node_a, node_b = type(a) is Node, type(b) is Node
        if node_a:
            if not node_b:
                return _const_second(graph, op, dtype, a, b)
            if a is b:
                if op == "sub":
                    return (0.0, a) if dtype.kind == "f" else (0, None)
                if op == "max" or op == "min":
                    return a, None
                if (op == "eq" or op == "le" or op == "ge" or op == "ne") and a.dtype.kind != "f":
                    return op != "ne", None
                if op in TOTAL_ORDER:  # reflexive for every value, NaN included
                    return op != "lt_to", None
            elif dtype.kind == "f" and (a.op == "neg" or b.op == "neg"):  # IEEE: x - y is x + (-y)
                if op == "add":
                    return simplify(graph, "sub", dtype, (a, b.args[0]) if b.op == "neg" else (b, a.args[0]), None)
                if op == "sub" and b.op == "neg":
                    return simplify(graph, "add", dtype, (a, b.args[0]), None)
                if op == "mul" and a.op == "neg" and b.op == "neg":
                    return simplify(graph, "mul", dtype, (a.args[0], b.args[0]), None)
            if op in COMMUTATIVE and b.id < a.id:
                a, b = b, a
            return graph.node(op, dtype, (a, b)), None
        if not node_b:
            return fold(op, dtype, args, param), None
        if op in COMMUTATIVE:
            return _const_second(graph, op, dtype, b, a)
        if op == "sub" and type(a) is not bool and a == 0:
            return _unary(graph, "neg", dtype, b, None)
        return graph.node(op, dtype, (a, b)), None
    if n == 1:
        a = args[0]
        if type(a) is not Node:
            return fold(op, dtype, args, param), None
        return _unary(graph, op, dtype, a, param)
    if all(type(x) is not Node for x in args):
        return fold(op, dtype, args, param), None
    if op == "select":
        which, cases = args[0], args[1:]
        if type(which) is not Node:
            return cases[int(which)], None
        first = cases[0]
        if all(c is first or (type(c) is not Node and type(c) is type(first) and c == first and
                              np.signbit(c) == np.signbit(first)) for c in cases[1:]):
            return first, None
    return graph.node(op, dtype, args, param), None
