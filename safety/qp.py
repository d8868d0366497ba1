"""daqp's QP solver, called through its C entry point from compiled code.

``daqp.solve`` (daqp's Cython wrapper) costs about 6 us a call here for the safety layer's 7-joint
QPs, of which the solver itself is ~2.5 us; the rest is the wrapper's per-call work (19 settings
converted, 8 buffer views, a result dict). In a 1 kHz tick that is a tenth of the filter. So the
layer calls ``daqp_quadprog`` (the function the wrapper calls, with the same default settings:
results are bit for bit the same) from its compiled kernels (:func:`kernels.daqp_solve`), and a
command's pass test, QP and check run in one compiled call (:func:`command`).

The C structs are daqp's ABI, not its API: their layouts (``kernels.DAQPProblem`` and the others)
are copied from daqp 0.11.0's ``csrc/include/types.h`` and ``api.h`` (its sdist), and pyproject
pins that release. Any other release takes ``daqp.solve`` (same answers, slower); ``BINDING`` says
which path is live.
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


_settings = _load_binding()
#: which path the layer's QPs take: "c" (daqp_quadprog from compiled code) or "python" (daqp.solve)
BINDING = "c" if _settings is not None else "python"


def solve(H: np.ndarray, f: np.ndarray, A: np.ndarray, bupper: np.ndarray, blower: np.ndarray,
          sense: np.ndarray) -> tuple[np.ndarray, int]:
    """min 0.5 x'Hx + f'x s.t. blower <= [x[:ms]; A x] <= bupper (ms = len(bupper) - rows of A):
    daqp's problem and conventions (``sense`` int32, 0 = hard inequality). Returns (x, exitflag);
    exitflag 1 is optimal, -1 infeasible. Arrays must be float64 (sense int32) and C-contiguous
    (else TypeError), and of matching sizes (else ValueError): nothing is handed to C otherwise."""
    if _settings is None:
        x, _fval, exitflag, _info = daqp.solve(H, f, A, bupper, blower, sense)
        return x, int(exitflag)
    return kernels.daqp_solve(H, f, A, bupper, blower, sense, _settings)


def command_python(tau: np.ndarray, lo: np.ndarray, hi: np.ndarray, Minv: np.ndarray, qdd_free: np.ndarray,
                   qlo: np.ndarray, qhi: np.ndarray, G: np.ndarray, h_rows: np.ndarray, weight: np.ndarray,
                   tau_max: np.ndarray, pos_lo: np.ndarray, pos_hi: np.ndarray, sense: np.ndarray,
                   tau_out: np.ndarray, codes_out: np.ndarray) -> tuple[bool, bool, int, float, int]:
    """A command's check: (passes, solved, number of active codes, |tau - tau_cmd|, exitflag); when
    solved, the QP's torque is in ``tau_out`` and its active codes in ``codes_out[:number]``.
    Through ``daqp.solve``, between compiled steps; where the binding is live, ``command`` is
    :func:`kernels.command_qp` itself with the settings bound (the same check in one compiled
    call, with no Python frame in between: that frame cost ~0.3 us a tick)."""
    passes, H, f, A, bu, bl = kernels.pass_or_qp(tau, lo, hi, Minv, qdd_free, qlo, qhi, G, h_rows, weight)
    if passes:
        return True, False, 0, 0.0, 1
    x, exitflag = solve(H, f, A, bu, bl, sense[: len(bu)])
    if exitflag != 1:
        return False, False, 0, 0.0, exitflag
    solved, tau_safe, codes, change = kernels.solution_terms(x, tau, lo, hi, tau_max, Minv, qdd_free, qlo, qhi,
                                                             pos_lo, pos_hi, G, h_rows, A, bu, bl)
    tau_out[:] = tau_safe
    codes_out[: len(codes)] = codes
    return False, solved, len(codes), change, exitflag


#: the layer's check of a command, (tau, lo, hi, Minv, qdd_free, qlo, qhi, G, h_rows, weight, tau_max,
#: pos_lo, pos_hi, sense, tau_out, codes_out) -> (passes, solved, codes, change, exitflag): see command_python
command = functools.partial(kernels.command_qp, _settings) if _settings is not None else command_python
