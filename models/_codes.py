"""Return codes and modes shared by the compiled kernels and their Python callers.

Kept apart from the kernels so that callers can read them without importing numba (the
ahead-of-time kernels need no numba at all, see :mod:`models._kernels`). Every kernel returns
``(code, index)``: ``index`` is the first offending sample for BAD_VALUE / NOT_INCREASING
(nothing was processed), the sample to resume at for NEED_ROOM.
"""
from __future__ import annotations

OK = 0
#: a NaN or infinite sample
BAD_VALUE = 1
#: a time not after the previous one
NOT_INCREASING = 2
#: the SDVES kernels' knot state is full: enlarge it and call again from ``index``
NEED_ROOM = 3

#: SDVES kernel modes: force from displacement, displacement from force
FORWARD, INVERSE = 0, 1

#: Rows of the sensitivity kernel's knot state: forward, and for the inverse also (V, SIV, QV)
#: of each of the 7 parameters (the memory of every displacement sensitivity)
SENS_ROWS = 9
SENS_ROWS_INVERSE = SENS_ROWS + 3 * 7
