"""Array type names shared by the packages' annotations (types only, no behaviour)."""
from __future__ import annotations

import numpy as np
import numpy.typing as npt

#: a float64 array; its shape is stated where it is used
FloatArray = npt.NDArray[np.float64]

#: a boolean array (masks, flags)
BoolArray = npt.NDArray[np.bool_]
