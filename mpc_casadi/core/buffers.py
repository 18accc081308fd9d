"""CasADi functions evaluated on preallocated numpy buffers (no DM conversion per call)."""

from __future__ import annotations

import casadi as ca
import numpy as np


def dense_outputs(fun: ca.Function) -> ca.Function:
    """``fun`` with every output densified (structural zeros stored), same inputs."""
    sym = ca.SX if fun.is_a("SXFunction") else ca.MX
    ins = [sym.sym(fun.name_in(i), fun.sparsity_in(i)) for i in range(fun.n_in())]
    outs = fun.call(ins)
    return ca.Function(f"{fun.name()}_dense", ins, [ca.densify(o) for o in outs],
                       fun.name_in(), fun.name_out())


class BufferedCall:
    """A CasADi function evaluated through ``Function.buffer`` on numpy arrays.

    The inputs are copied into preallocated C-ordered arrays whose memory CasADi reads as its
    column-major matrices (an array of shape ``(cols, rows)`` is the ``rows × cols`` input; a
    vector is a column), and the dense outputs are written into preallocated arrays. Calling
    returns the outputs: a vector as a 1-D array, a ``rows × cols`` matrix as a ``(rows, cols)``
    view. The returned arrays are overwritten by the next call (copy what must be kept).

    Parameters
    ----------
    fun
        The function; sparse outputs are densified first (:func:`dense_outputs`).
    shapes
        The numpy shape of each input (default: ``(rows·cols,)``).

    """

    def __init__(self, fun: ca.Function, shapes: tuple[tuple[int, ...], ...] | None = None) -> None:
        if any(not fun.sparsity_out(i).is_dense() for i in range(fun.n_out())):
            fun = dense_outputs(fun)
        self.fun = fun
        if shapes is None:
            shapes = tuple((fun.numel_in(i),) for i in range(fun.n_in()))
        self.args = [np.zeros(shape) for shape in shapes]
        self._flat = [np.zeros(fun.numel_out(i)) for i in range(fun.n_out())]
        self.outputs = [
            flat if fun.size2_out(i) == 1 else flat.reshape(fun.size2_out(i), fun.size1_out(i)).T
            for i, flat in enumerate(self._flat)
        ]
        if not hasattr(fun, "buffer"):  # CasADi < 3.6: the ordinary call, copied out
            self._eval = self._call
            return
        self._buf, self._eval = fun.buffer()
        for i, arr in enumerate(self.args):
            self._buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate(self._flat):
            self._buf.set_res(i, memoryview(arr))

    def _call(self) -> None:
        ins = [ca.DM(arr.reshape(-1).reshape(self.fun.size2_in(i), self.fun.size1_in(i)).T)
               for i, arr in enumerate(self.args)]
        for flat, res in zip(self._flat, self.fun.call(ins), strict=True):
            flat[:] = np.asarray(res).reshape(-1, order="F")

    def __call__(self, *arrays: np.ndarray) -> list[np.ndarray]:
        """Evaluate at ``arrays`` (one per input, of its shape); return the outputs."""
        for dst, src in zip(self.args, arrays, strict=True):
            np.copyto(dst, src)
        self._eval()
        return self.outputs
