"""daqp's QP solver, called through its C entry point from compiled code.

``daqp.solve`` (daqp's Cython wrapper) costs about 6 us a call here for the safety layer's 7-joint
QPs, of which the solver itself is ~2.5 us; the rest is the wrapper's per-call work (19 settings
converted, 8 buffer views, a result dict). In a 1 kHz tick that is a tenth of the filter. So
:func:`solve` calls ``daqp_quadprog`` (the same function the wrapper calls, with the same default
settings: results are bit for bit the same) from a numba kernel, in 4 us, and 5-6 us less per
filtered tick in the fuzz campaigns of ``tether bench safety``, where caches are cold.

The C structs are daqp's ABI, not its API: their layouts below are copied from daqp 0.11.0's
``csrc/include/types.h`` and ``api.h`` (the sdist). The binding is used only for a daqp release
whose layout is listed in ``_LAYOUT_VERSIONS``; any other falls back to ``daqp.solve`` (same
answers, slower), and ``BINDING`` says which path is live.
"""

from __future__ import annotations

import ctypes
import importlib.metadata
from ctypes import c_double, c_int, c_uint64

import daqp
import numpy as np
from numba import njit, types

#: daqp releases whose DAQPProblem / DAQPSettings / DAQPResult layouts are the ones below
_LAYOUT_VERSIONS = ("0.11.0",)


class _Problem(ctypes.Structure):  # DAQPProblem (types.h); pointers as 64-bit addresses
    _fields_ = [("n", c_int), ("m", c_int), ("ms", c_int),
                ("H", c_uint64), ("f", c_uint64), ("A", c_uint64), ("bupper", c_uint64), ("blower", c_uint64),
                ("sense", c_uint64), ("break_points", c_uint64), ("nh", c_int), ("problem_type", c_int)]


class _Settings(ctypes.Structure):  # DAQPSettings (types.h), filled by daqp_default_settings
    _fields_ = ([(k, c_double) for k in ("primal_tol", "dual_tol", "zero_tol", "pivot_tol", "progress_tol")]
                + [("cycle_tol", c_int), ("iter_limit", c_int)]
                + [(k, c_double) for k in ("fval_bound", "eps_prox", "eta_prox", "rho_soft", "rel_subopt",
                                           "abs_subopt", "sing_tol", "refactor_tol", "time_limit", "w_soft")]
                + [("eq_reduction", c_int), ("presolve", c_int)])


class _Result(ctypes.Structure):  # DAQPResult (api.h)
    _fields_ = [("x", c_uint64), ("lam", c_uint64), ("fval", c_double), ("soft_slack", c_double),
                ("exitflag", c_int), ("iter", c_int), ("nodes", c_int), ("solve_time", c_double),
                ("setup_time", c_double)]


def _daqp_version() -> str:
    try:
        return importlib.metadata.version("daqp")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


_PROBLEM = np.dtype(_Problem)
_RESULT = np.dtype(_Result)
# void daqp_quadprog(DAQPResult*, DAQPProblem*, DAQPSettings*), resolved by name at link time
_quadprog = types.ExternalFunction("daqp_quadprog", types.void(types.uintp, types.uintp, types.uintp))


@njit(cache=True)
def _solve_c(H, f, A, bupper, blower, sense, settings):  # noqa: ANN001,ANN202
    """daqp_quadprog on the arrays (C-contiguous), as daqp.solve calls it: (x, exitflag)."""
    n, m = H.shape[0], bupper.shape[0]
    x, lam = np.empty(n), np.empty(max(m, 1))
    problem, result = np.zeros(1, dtype=_PROBLEM), np.zeros(1, dtype=_RESULT)
    p, r = problem[0], result[0]
    p.n, p.m, p.ms = n, m, m - A.shape[0]
    p.H, p.f, p.A = H.ctypes.data, f.ctypes.data, A.ctypes.data
    p.bupper, p.blower, p.sense = bupper.ctypes.data, blower.ctypes.data, sense.ctypes.data
    r.x, r.lam = x.ctypes.data, lam.ctypes.data
    _quadprog(result.ctypes.data, problem.ctypes.data, settings.ctypes.data)
    return x, result[0].exitflag


def _load_binding() -> np.ndarray | None:
    """daqp's default settings (the DAQPSettings bytes) once daqp_quadprog is resolved, or None
    where this daqp's layout is not known or its library does not export the entry points."""
    if _daqp_version() not in _LAYOUT_VERSIONS or ctypes.sizeof(ctypes.c_void_p) != 8:
        return None
    try:
        lib = ctypes.CDLL(daqp.__file__)
        quadprog, defaults = lib.daqp_quadprog, lib.daqp_default_settings
    except (OSError, AttributeError):
        return None
    import llvmlite.binding as llvm

    # compiled code refers to the function by name (so numba's disk cache stays valid): resolve it here
    llvm.add_symbol("daqp_quadprog", ctypes.cast(quadprog, ctypes.c_void_p).value)
    settings = _Settings()
    defaults(ctypes.byref(settings))
    # one signature and no other: C-contiguous float64 arrays, int32 sense (the kernel passes raw
    # pointers, so a strided view or another dtype must be refused, not read as if it were one)
    vec, mat = types.float64[::1], types.float64[:, ::1]
    _solve_c.compile((mat, vec, mat, vec, vec, types.int32[::1], types.uint8[::1]))
    _solve_c.disable_compile()
    return np.frombuffer(bytes(settings), np.uint8).copy()


_settings = _load_binding()
#: which path :func:`solve` takes: "c" (daqp_quadprog from compiled code) or "python" (daqp.solve)
BINDING = "c" if _settings is not None else "python"


def solve(H: np.ndarray, f: np.ndarray, A: np.ndarray, bupper: np.ndarray, blower: np.ndarray,
          sense: np.ndarray, use_binding: bool = True) -> tuple[np.ndarray, int]:
    """min 0.5 x'Hx + f'x s.t. blower <= [x[:ms]; A x] <= bupper (ms = len(bupper) - rows of A):
    daqp's problem and conventions (``sense`` int32, 0 = hard inequality). Returns (x, exitflag);
    exitflag 1 is optimal, -1 infeasible. Arrays must be float64 (sense int32) and C-contiguous;
    ``use_binding=False`` takes daqp.solve."""
    if _settings is None or not use_binding:
        x, _fval, exitflag, _info = daqp.solve(H, f, A, bupper, blower, sense)
        return x, int(exitflag)
    return _solve_c(H, f, A, bupper, blower, sense, _settings)
