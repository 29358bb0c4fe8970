"""CasADi SX Functions evaluated over a batch of robots with numpy: one walker over the
instruction list, two consumers (this numpy replay and the C emitter of the DSLC kernel).

``Function.map`` interprets the instruction list once per robot; replaying the same instruction list on [M] columns costs a fixed number of numpy
operations whatever M is.  The expression is the CasADi model itself, nothing is hand-written.
"""

from __future__ import annotations

from typing import Iterator, NamedTuple

import numpy as np


class Instruction(NamedTuple):
    """One SX instruction: ``op`` is CasADi's name (``OP_ADD``, ...); ``kind`` is ``input``
    (``arg`` = (input index, nonzero)), ``output`` (``out`` = (output index, nonzero), ``arg`` =
    (work slot,)), ``const`` (``value``) or ``op`` (``arg`` = work slots); ``out`` is a work
    slot otherwise."""

    kind: str
    op: str
    out: tuple
    arg: tuple
    value: float = 0.0


def instructions(function) -> Iterator[Instruction]:
    """The instruction list of an SX ``function`` as :class:`Instruction` tuples."""
    import casadi as ca

    names = {getattr(ca, k): k for k in dir(ca) if k.startswith("OP_")}
    for k in range(function.n_instructions()):
        op = names.get(function.instruction_id(k), "?")
        i, o = tuple(function.instruction_input(k)), tuple(function.instruction_output(k))
        if op == "OP_CONST":
            yield Instruction("const", op, o, (), float(function.instruction_constant(k)))
        elif op == "OP_INPUT":
            yield Instruction("input", op, o, i)
        elif op == "OP_OUTPUT":
            yield Instruction("output", op, o, i)
        else:
            yield Instruction("op", op, o, i)


class BatchProgram:
    """An SX Function evaluated over M robots, one vectorised numpy operation per instruction.

    An operation this replayer does not know raises ``NotImplementedError`` at construction
    (callers fall back to ``Function.map``).
    """

    UNARY = {"OP_NEG": np.negative, "OP_SIN": np.sin, "OP_COS": np.cos, "OP_TAN": np.tan, "OP_SQRT": np.sqrt,
             "OP_SQ": np.square, "OP_FABS": np.abs, "OP_EXP": np.exp, "OP_LOG": np.log, "OP_TANH": np.tanh,
             "OP_TWICE": lambda a: 2.0 * a, "OP_ASSIGN": lambda a: a, "OP_NOT": lambda a: (a == 0).astype(float),
             "OP_ATAN": np.arctan, "OP_SIGN": np.sign, "OP_FLOOR": np.floor, "OP_CEIL": np.ceil}
    BINARY = {"OP_ADD": np.add, "OP_SUB": np.subtract, "OP_MUL": np.multiply, "OP_DIV": np.divide,
              "OP_ATAN2": np.arctan2, "OP_POW": np.power, "OP_CONSTPOW": np.power, "OP_FMIN": np.minimum,
              "OP_FMAX": np.maximum, "OP_LT": lambda a, b: (a < b).astype(float),
              "OP_LE": lambda a, b: (a <= b).astype(float), "OP_EQ": lambda a, b: (a == b).astype(float),
              "OP_NE": lambda a, b: (a != b).astype(float),
              "OP_AND": lambda a, b: ((a != 0) & (b != 0)).astype(float),
              "OP_OR": lambda a, b: ((a != 0) | (b != 0)).astype(float),
              "OP_IF_ELSE_ZERO": lambda c, a: np.where(c != 0, a, 0.0)}

    def __init__(self, function):
        self.out_sizes = [function.nnz_out(i) for i in range(function.n_out())]
        if any(function.nnz_out(i) != function.numel_out(i) for i in range(function.n_out())):
            raise NotImplementedError("sparse outputs")
        # CasADi's work slots resolved once into single-assignment positions of one flat list
        # (inputs, then constants, then every operation's result), so a call is one loop over
        # the operations with no dispatch on instruction kinds.
        inputs, consts, ops, outputs = [], [], [], []
        slot: dict[int, tuple[str, int]] = {}
        for ins in instructions(function):
            if ins.kind == "input":
                slot[ins.out[0]] = ("in", len(inputs))
                inputs.append((ins.arg[0], ins.arg[1]))
            elif ins.kind == "const":
                slot[ins.out[0]] = ("const", len(consts))
                consts.append(ins.value)
            elif ins.kind == "output":
                outputs.append((ins.out[0], ins.out[1], slot[ins.arg[0]]))
            elif ins.op in self.UNARY:
                ops.append((self.UNARY[ins.op], slot[ins.arg[0]], None))
                slot[ins.out[0]] = ("op", len(ops) - 1)
            elif ins.op in self.BINARY:
                ops.append((self.BINARY[ins.op], slot[ins.arg[0]], slot[ins.arg[1]]))
                slot[ins.out[0]] = ("op", len(ops) - 1)
            else:
                raise NotImplementedError(ins.op)
        n_in, n_c = len(inputs), len(consts)
        pos = lambda src: src[1] + {"in": 0, "const": n_in, "op": n_in + n_c}[src[0]]  # noqa: E731
        self._inputs, self._consts = inputs, consts
        self._ops = [(fn, n_in + n_c + k, pos(a), -1 if b is None else pos(b)) for k, (fn, a, b) in enumerate(ops)]
        self._outputs = [(o, e, pos(src)) for o, e, src in outputs]
        self._size = n_in + n_c + len(ops)
        self.program = self._ops

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        """args: [M, size_in] arrays -> outputs [M, size_out] (column-major entries)."""
        m = args[0].shape[0]
        cols = [np.ascontiguousarray(a.T) for a in args]                         # [size_in, M]
        outs = [np.zeros((m, s)) for s in self.out_sizes]
        self._run(cols, [o.T for o in outs], m)
        return outs

    def rows(self, *args, m: int) -> list[np.ndarray]:
        """The same on rows: each argument indexable by entry (an array [size_in, M], whose rows
        are robots' columns, or a sequence of scalars shared by every robot) -> outputs
        [size_out, M].  No transposes: for callers that keep their state entry-major."""
        outs = [np.empty((s, m)) for s in self.out_sizes]
        self._run(args, outs, m)
        return outs

    def _run(self, cols, outs, m: int) -> None:
        """Replay on entry-indexable inputs ``cols``, writing output entry e of output o to
        ``outs[o][e]`` (broadcast if the instruction's value is a scalar)."""
        env = [cols[a][e] for a, e in self._inputs] + [np.full(m, c) for c in self._consts]
        env.extend([None] * len(self._ops))
        for fn, out, a, b in self._ops:
            env[out] = fn(env[a]) if b < 0 else fn(env[a], env[b])
        for o, e, k in self._outputs:
            outs[o][e] = env[k]
