"""daqp's QP solver, called through its C entry point from compiled code.

``daqp.solve`` (daqp's Cython wrapper) spends more on its per-call work (settings converted,
buffer views, a result dict) than the solver spends on the safety layer's small QPs. So the layer
calls ``daqp_quadprog`` (the function the wrapper calls, with the same default settings:
results are bit for bit the same) from its compiled kernels (:func:`kernels.daqp_solve`), and a
command's pass test, QP and check run in one compiled call (:func:`command`).

The C structs are daqp's ABI, not its API: their layouts (``kernels.DAQPProblem`` and the others)
are copied from daqp 0.11.0's ``csrc/include/types.h`` and ``api.h`` (its sdist), and pyproject
pins that release; with another release tether.safety does not import (one path for the QPs,
not a slower second one beside it).
"""

from __future__ import annotations

import ctypes
import functools
import importlib.metadata

import daqp
import numpy as np
from numba import types

from . import kernels

#: daqp releases whose DAQPProblem / DAQPSettings / DAQPResult layouts are those in kernels
_LAYOUT_VERSIONS = ("0.11.0",)


def _daqp_version() -> str:
    try:
        return importlib.metadata.version("daqp")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _load_binding() -> np.ndarray | None:
    """daqp's default settings (the DAQPSettings bytes) once daqp_quadprog is resolved for the
    compiled kernels, or None where this daqp's layout is not known or its library does not export
    the entry points."""
    if _daqp_version() not in _LAYOUT_VERSIONS or ctypes.sizeof(ctypes.c_void_p) != 8:
        return None
    try:
        lib = ctypes.CDLL(daqp.__file__)
        quadprog, defaults = lib.daqp_quadprog, lib.daqp_default_settings
    except (OSError, AttributeError):
        return None
    import llvmlite.binding as llvm

    llvm.add_symbol("daqp_quadprog", ctypes.cast(quadprog, ctypes.c_void_p).value)
    settings = kernels.DAQPSettings()
    defaults(ctypes.byref(settings))
    # daqp_solve hands raw pointers to C: one signature and no other (C-contiguous float64, int32
    # sense), so that a strided view or another dtype is refused, not read as if it were one
    vec, mat = types.float64[::1], types.float64[:, ::1]
    if not kernels.daqp_solve.signatures:  # once per process (a reload of this module finds it done)
        kernels.daqp_solve.compile((mat, vec, mat, vec, vec, types.int32[::1], types.uint8[::1]))
        kernels.daqp_solve.disable_compile()
    return np.frombuffer(bytes(settings), np.uint8).copy()


_loaded = _load_binding()
if _loaded is None:  # one path: the layer's QPs run in compiled code or not at all
    raise ImportError(f"tether.safety needs daqp {' or '.join(_LAYOUT_VERSIONS)} (its C entry point, whose struct "
                      f"layouts tether copies); found daqp {_daqp_version()}: "
                      f"pip install 'daqp=={_LAYOUT_VERSIONS[0]}'")
_settings: np.ndarray = _loaded


def solve(H: np.ndarray, f: np.ndarray, A: np.ndarray, bupper: np.ndarray, blower: np.ndarray,
          sense: np.ndarray) -> tuple[np.ndarray, int]:
    """min 0.5 x'Hx + f'x s.t. blower <= [x[:ms]; A x] <= bupper (ms = len(bupper) - rows of A):
    daqp's problem and conventions (``sense`` int32, 0 = hard inequality). Returns (x, exitflag);
    exitflag 1 is optimal, -1 infeasible. Arrays must be float64 (sense int32) and C-contiguous
    (else TypeError), and of matching sizes (else ValueError): nothing is handed to C otherwise."""
    return kernels.daqp_solve(H, f, A, bupper, blower, sense, _settings)


#: the layer's check of a command, (tau, lo, hi, Minv, qdd_free, qlo, qhi, G, h_rows, weight, tau_max,
#: bound ids, row base, sense, tau_out, codes_out) -> (passes, solved, codes, change, exitflag):
#: :func:`kernels.command_qp` with daqp's settings bound
command = functools.partial(kernels.command_qp, _settings)
