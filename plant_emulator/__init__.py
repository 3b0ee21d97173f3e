"""Plant side of the hydraulic HIL rig: boom, cylinder and valve dynamics, sensor models.

Data flow: valve command -> :mod:`plant_emulator.dynamics` (integrated at its sub-step)
-> :mod:`plant_emulator.sensors` -> sensor sample.
"""

import hydraulic_hil_dbc  # noqa: F401  (first: the numba cache of a read-only install)

from .params import ConfigError, PlantEmulatorError, PlantParams, load_params

__all__ = ["ConfigError", "PlantEmulatorError", "PlantParams", "load_params"]
__version__ = "0.1.0"
