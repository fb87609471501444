"""Type tests of values read from flags, config files and JSON, shared by every validator.

JSON booleans are not numbers here (``true`` is no step count), and NumPy scalars count as
the Python numbers they hold.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def is_int(value: Any) -> bool:
    """Whether ``value`` is an integer (Python or NumPy), not a bool."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def is_real(value: Any) -> bool:
    """Whether ``value`` is a real number (Python or NumPy int/float), not a bool."""
    return is_int(value) or isinstance(value, float | np.floating)
