"""The in-process closed loop of ``delta-hil sim`` and of sweeps, as one compiled call a run.

Written in Cython's pure Python mode like the kernels it drives (the controller's
:class:`controller.tick.Loop` and the rig's :class:`delta_hil.model.kernel.Rig`):
per tick it runs the controller's tick on the rig's counters, records the
telemetry row, applies the simulator's end rules in the order of
:func:`delta_hil.app.experiment.simulate` and advances the rig by one sample. It
reads and writes the kernels' state arrays directly and calls two methods a tick
(the controller's tick, the rig's sample). The same file runs interpreted, and
:func:`simulate` falls back to its Python loop where this loop cannot serve (a law
in Python, a reference table longer than one chunk).
"""
from __future__ import annotations

import cython

#: True in the extension module, False where this source is interpreted
COMPILED: bool = cython.compiled

# how the run ended (OK: all ticks done)
OK = cython.declare(cython.int, 0)
FAULT = cython.declare(cython.int, 1)  # the controller latched a fault (its status is returned)
DIVERGED = cython.declare(cython.int, 2)  # a joint's tracking error past the limit
PLANT = cython.declare(cython.int, 3)  # the rig's sample failed (its status is returned)
LIMIT = cython.declare(cython.int, 4)  # driven into a mechanical stop with the amplifiers on and a command not 0 V
#: the endings by name
ENDINGS: dict[str, int] = {"ok": OK, "fault": FAULT, "diverged": DIVERGED, "plant": PLANT, "limit": LIMIT}

# where a telemetry group comes from: the controller's floats or integers, the rig's floats, the reference rows
FROM_LOOP_X = cython.declare(cython.int, 0)
FROM_LOOP_N = cython.declare(cython.int, 1)
FROM_RIG_X = cython.declare(cython.int, 2)
FROM_REF_TH = cython.declare(cython.int, 3)
FROM_REF_P = cython.declare(cython.int, 4)
#: the sources by name
SOURCES: dict[str, int] = {"loop_x": FROM_LOOP_X, "loop_n": FROM_LOOP_N, "rig_x": FROM_RIG_X, "ref_theta": FROM_REF_TH,
                           "ref_p": FROM_REF_P}


@cython.ccall
def run(loop: object, rig: object, ticks: cython.Py_ssize_t, ref_th: cython.double[:, :], ref_p: cython.double[:, :],
        rows: cython.Py_ssize_t, sources: cython.long[:], offsets: cython.long[:], out: cython.double[:, :],
        index: tuple, diverged_deg: cython.double) -> tuple[cython.Py_ssize_t, cython.int, cython.int]:
    """Up to ``ticks`` ticks of the controller ``loop`` (its reference attached) on the rig ``rig``; row k of ``out``
    gets, for telemetry group g, the three values at ``offsets[g]`` of source ``sources[g]`` (the reference rows of
    tick k, clamped to ``rows``). ``index``: (the rig's theta, p, counts, hit and enabled indices, the loop's
    codes and fault indices; p is recorded through ``offsets``). Returns (the last tick done, how the run ended, the status that ended it)."""
    lx: cython.double[:] = loop.xs
    ln: cython.longlong[:] = loop.ns
    rx: cython.double[:] = rig.xs
    rn: cython.longlong[:] = rig.ns
    TH: cython.Py_ssize_t = index[0]
    COUNTS: cython.Py_ssize_t = index[2]
    HIT: cython.Py_ssize_t = index[3]
    ENABLED: cython.Py_ssize_t = index[4]
    CODES: cython.Py_ssize_t = index[5]
    FAULTED: cython.Py_ssize_t = index[6]
    step = rig.step
    tick = loop.tick_counts
    groups: cython.Py_ssize_t = sources.shape[0]
    deg: cython.double = 180.0 / 3.141592653589793  # math.degrees' factor
    k: cython.Py_ssize_t
    g: cython.Py_ssize_t
    j: cython.Py_ssize_t
    o: cython.Py_ssize_t
    r: cython.Py_ssize_t
    st: cython.int
    err: cython.double
    for k in range(ticks):
        st = tick(rn[COUNTS], rn[COUNTS + 1], rn[COUNTS + 2])
        r = min(k, rows - 1)
        for g in range(groups):  # the row of tick k: the controller's signals after its tick, the rig before its sample
            o = offsets[g]
            for j in range(3):
                if sources[g] == FROM_LOOP_X:
                    out[k, 3 * g + j] = lx[o + j]
                elif sources[g] == FROM_LOOP_N:
                    out[k, 3 * g + j] = ln[o + j]
                elif sources[g] == FROM_RIG_X:
                    out[k, 3 * g + j] = rx[o + j]
                elif sources[g] == FROM_REF_TH:
                    out[k, 3 * g + j] = ref_th[r, j]
                else:
                    out[k, 3 * g + j] = ref_p[r, j]
        if ln[FAULTED] != 0:
            return k, FAULT, st
        err = max(abs(rx[TH] - ref_th[r, 0]), abs(rx[TH + 1] - ref_th[r, 1]), abs(rx[TH + 2] - ref_th[r, 2]))
        if err * deg > diverged_deg:
            return k, DIVERGED, 0
        st = step(ln[CODES], ln[CODES + 1], ln[CODES + 2])
        if st != 0:
            return k, PLANT, st
        if (rn[HIT] or rn[HIT + 1] or rn[HIT + 2]) and rn[ENABLED] and (ln[CODES] or ln[CODES + 1] or ln[CODES + 2]):
            return k, LIMIT, 0
    return ticks - 1, OK, 0
