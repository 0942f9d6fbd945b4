"""Array operations in which an objective term is written once for torch and CasADi.

A term registered with ``@objective(..., xp=True)`` computes only with

* Python arithmetic ``+ - * / **`` and unary ``-`` (operands: arrays and Python numbers),
* numpy-style indexing ``a[..., 0]``, ``a[:, 2:-1]``, ``a[..., None]`` and ``a.shape``,
* the functions of this module: ``abs sqrt exp log cos sin tanh square relu clip minimum
  maximum sum mean amin amax with_current``.

The same function then runs

* on torch tensors (guidance loss, MCTS reward): every function is the torch call of the same
  name, so the batched ``[B, T, 4]`` fast path keeps its speed and autograd;
* on CasADi expressions (the refiner's cost): each array is a :class:`Sym`, an MX/SX column with
  a numpy shape and numpy broadcasting, batch size B = 1. The registry compiles the term into its
  CasADi form; no ``.casadi`` twin is written.

Both backends hand the term the same layout (ego ``[B, T, 4]``, context fields of the same
names and shapes, ego-local frame): docs/OBJECTIVES.md, "Writing an objective".
"""

from __future__ import annotations

import math
import operator

import casadi as ca
import numpy as np
import torch

__all__ = ["Sym", "abs", "sqrt", "exp", "log", "cos", "sin", "tanh", "square", "relu", "clip",
           "minimum", "maximum", "sum", "mean", "amin", "amax", "with_current"]


def _is_casadi(a) -> bool:
    return type(a).__module__.startswith("casadi")


class Sym:
    """A CasADi expression with a numpy shape: ``mx`` holds the elements row-major in one column.

    Arithmetic broadcasts like numpy (operands: Sym, Python numbers, numpy arrays); indexing
    takes numpy keys. Build one with :meth:`of` (a CasADi matrix) or :meth:`const` (numpy).
    """

    __slots__ = ("mx", "shape")
    __array_priority__ = 1000  # numpy operands defer to Sym's operators

    def __init__(self, mx, shape):
        self.mx = mx
        self.shape = tuple(int(s) for s in shape)
        if mx.numel() != math.prod(self.shape):
            raise ValueError(f"Sym: {mx.numel()} elements for shape {self.shape}")

    @classmethod
    def of(cls, m, shape=None) -> "Sym":
        """A CasADi matrix ``[r, c]`` as an array of ``shape`` (default ``(r, c)``), row-major."""
        flat = ca.vec(m.T) if m.shape[1] > 1 else m
        return cls(flat, m.shape if shape is None else shape)

    @classmethod
    def const(cls, a) -> "Sym":
        """A numpy array (or number) as a constant Sym."""
        a = np.asarray(a, np.float64)
        return cls(ca.DM(a.ravel()), a.shape)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    def _index(self):
        return np.arange(self.size).reshape(self.shape)

    def _take(self, idx: np.ndarray) -> "Sym":
        """Gather the elements at flat positions ``idx`` (any shape) -> Sym of idx.shape."""
        flat = idx.ravel()
        if flat.size == self.size and (flat == np.arange(self.size)).all():
            return Sym(self.mx, idx.shape)
        return Sym(self.mx[flat.tolist()], idx.shape)

    def expand(self, shape) -> "Sym":
        """Broadcast to ``shape`` (numpy rules), materialised."""
        shape = tuple(shape)
        if shape == self.shape:
            return self
        if self.size == 1:
            return Sym(ca.repmat(self.mx, math.prod(shape), 1), shape)
        return self._take(np.broadcast_to(self._index(), shape))

    def __getitem__(self, key) -> "Sym":
        return self._take(self._index()[key])

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"Sym(shape={self.shape}, {type(self.mx).__name__})"

    # ------------------------------------------------------------------ arithmetic
    def _binary(self, other, op, swap=False):
        if isinstance(other, (int, float, np.generic)) and not isinstance(other, bool):
            other = float(other)
            return Sym(op(other, self.mx) if swap else op(self.mx, other), self.shape)
        if not isinstance(other, Sym):
            if _is_casadi(other) or isinstance(other, np.ndarray):
                other = Sym.const(other) if isinstance(other, np.ndarray) else Sym.of(other)
            else:
                return NotImplemented
        a, b = (other, self) if swap else (self, other)
        shape = np.broadcast_shapes(a.shape, b.shape)
        am = a.mx if a.size == 1 else a.expand(shape).mx  # CasADi broadcasts 1 x 1 operands
        bm = b.mx if b.size == 1 else b.expand(shape).mx
        return Sym(op(am, bm), shape)

    def __add__(self, o):
        return self._binary(o, operator.add)

    def __radd__(self, o):
        return self._binary(o, operator.add, True)

    def __sub__(self, o):
        return self._binary(o, operator.sub)

    def __rsub__(self, o):
        return self._binary(o, operator.sub, True)

    def __mul__(self, o):
        return self._binary(o, operator.mul)

    def __rmul__(self, o):
        return self._binary(o, operator.mul, True)

    def __truediv__(self, o):
        return self._binary(o, operator.truediv)

    def __rtruediv__(self, o):
        return self._binary(o, operator.truediv, True)

    def __pow__(self, o):
        return self._binary(o, operator.pow)

    def __rpow__(self, o):
        return self._binary(o, operator.pow, True)

    def __neg__(self):
        return Sym(-self.mx, self.shape)

    def __pos__(self):
        return self


# ----------------------------------------------------------------------------- elementwise
def _elementwise(name: str, ca_name: str, doc: str):
    def fn(a):
        if isinstance(a, Sym):
            return Sym(getattr(ca, ca_name)(a.mx), a.shape)
        if _is_casadi(a):
            return getattr(ca, ca_name)(a)
        return getattr(a, name)()

    fn.__name__ = fn.__qualname__ = name
    fn.__doc__ = doc
    return fn


abs = _elementwise("abs", "fabs", "|a|.")  # the namespace mirrors torch's names
sqrt = _elementwise("sqrt", "sqrt", "Square root.")
exp = _elementwise("exp", "exp", "e ** a.")
log = _elementwise("log", "log", "Natural logarithm.")
cos = _elementwise("cos", "cos", "Cosine.")
sin = _elementwise("sin", "sin", "Sine.")
tanh = _elementwise("tanh", "tanh", "Hyperbolic tangent.")


def square(a):
    """a ** 2."""
    if isinstance(a, Sym):
        return Sym(a.mx ** 2, a.shape)
    if _is_casadi(a):
        return a ** 2
    return a.square()


def clip(a, lo=None, hi=None):
    """``min(max(a, lo), hi)`` with number bounds (None: unbounded); torch ``clamp``."""
    if isinstance(a, Sym) or _is_casadi(a):
        m = a.mx if isinstance(a, Sym) else a
        if lo is not None:
            m = ca.fmax(m, lo)
        if hi is not None:
            m = ca.fmin(m, hi)
        return Sym(m, a.shape) if isinstance(a, Sym) else m
    if hi is None:
        return a.clamp_min(lo)
    if lo is None:
        return a.clamp_max(hi)
    return a.clamp(lo, hi)


def relu(a):
    """max(a, 0) (torch ``clamp_min(0.0)``)."""
    return clip(a, 0.0)


def _pairwise(a, b, torch_name: str, ca_name: str):
    if isinstance(a, Sym) or isinstance(b, Sym):
        s = a if isinstance(a, Sym) else b
        return s._binary(b if s is a else a, getattr(ca, ca_name), swap=s is b)
    if _is_casadi(a) or _is_casadi(b):
        return getattr(ca, ca_name)(a, b)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return (min if torch_name == "minimum" else max)(a, b)

    if not isinstance(a, torch.Tensor):  # a number takes the tensor's dtype and device
        a = torch.as_tensor(a, dtype=b.dtype, device=b.device)
    elif not isinstance(b, torch.Tensor):
        b = torch.as_tensor(b, dtype=a.dtype, device=a.device)
    return getattr(torch, torch_name)(a, b)


def minimum(a, b):
    """Elementwise minimum (broadcasting; numbers, tensors, Sym or raw CasADi)."""
    return _pairwise(a, b, "minimum", "fmin")


def maximum(a, b):
    """Elementwise maximum (broadcasting; numbers, tensors, Sym or raw CasADi)."""
    return _pairwise(a, b, "maximum", "fmax")


# ----------------------------------------------------------------------------- reductions
def _groups(a: Sym, axis: int) -> tuple[np.ndarray, tuple]:
    """Flat positions ``[n_out, k]`` of the elements reduced along ``axis``, and the out shape."""
    idx = np.moveaxis(a._index(), axis, -1)
    return idx.reshape(-1, idx.shape[-1]), idx.shape[:-1]


def _sum_sym(a: Sym, axis: int) -> Sym:
    groups, shape = _groups(a, axis)
    rows = np.repeat(np.arange(groups.shape[0]), groups.shape[1])
    sel = ca.DM(ca.Sparsity.triplet(groups.shape[0], a.size, rows.tolist(),
                                    groups.ravel().tolist()), 1.0)
    return Sym(ca.mtimes(sel, a.mx), shape)


def _tree_sym(a: Sym, axis: int, fn) -> Sym:
    """Reduce along ``axis`` with a binary ``fn`` in a balanced tree (log2(k) levels)."""
    groups, shape = _groups(a, axis)
    mx = a.mx
    while groups.shape[1] > 1:
        n, k = groups.shape
        h = k // 2
        pair = fn(mx[groups[:, :h].ravel().tolist()], mx[groups[:, h:2 * h].ravel().tolist()])
        if k % 2:  # the odd column goes up a level unchanged
            mx = ca.vertcat(pair, mx[groups[:, -1].tolist()])
            groups = np.c_[np.arange(n * h).reshape(n, h), n * h + np.arange(n)]
        else:
            mx, groups = pair, np.arange(n * h).reshape(n, h)
    return Sym(mx if groups.size == mx.numel() and (groups.ravel() == np.arange(groups.size)).all()
               else mx[groups.ravel().tolist()], shape)


def sum(a, axis: int):
    """Sum over ``axis``."""
    if isinstance(a, Sym):
        return _sum_sym(a, axis)
    return a.sum(axis)


def mean(a, axis: int):
    """Mean over ``axis``."""
    if isinstance(a, Sym):
        return _sum_sym(a, axis) / a.shape[axis]
    return a.mean(axis)


def amin(a, axis: int):
    """Minimum over ``axis``."""
    if isinstance(a, Sym):
        return _tree_sym(a, axis, ca.fmin)
    return a.amin(axis)


def amax(a, axis: int):
    """Maximum over ``axis``."""
    if isinstance(a, Sym):
        return _tree_sym(a, axis, ca.fmax)
    return a.amax(axis)


# ----------------------------------------------------------------------------- time axis
def with_current(a, current):
    """The current value first: ``a [B, T, ...]``, ``current [...]`` -> ``[B, T + 1, ...]``.

    E.g. ``with_current(ego[..., :2], ctx.ego_state0[:2])``: positions from the present on.
    """
    if isinstance(a, Sym):
        if not isinstance(current, Sym):
            current = Sym.const(current)
        first = current.expand((a.shape[0], 1) + a.shape[2:])
        idx_a = a._index() + first.size
        idx = np.concatenate([first._index(), idx_a], axis=1)
        return Sym(ca.vertcat(first.mx, a.mx), (first.size + a.size,))._take(idx)

    if current.dtype != a.dtype:  # .to() costs microseconds even when it returns self
        current = current.to(a.dtype)
    return torch.cat([current.expand(a.shape[0], 1, *a.shape[2:]), a], 1)
