"""Meta-World demonstrations: collection, HDF5 storage, camera geometry and open-loop replay."""

import os

# Headless rendering: must be chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")
