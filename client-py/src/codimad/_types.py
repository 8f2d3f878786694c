"""Types shared by the transports and the code above them.

It imports neither, so nothing here can close an import cycle.
"""

from __future__ import annotations

from typing import Any

import numpy.typing as npt

#: Reset/step results: tensor name -> array, as in the safetensors body.
Tensors = dict[str, npt.NDArray[Any]]
