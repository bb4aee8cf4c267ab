"""``mujoco.mjx``, imported without the two lines it prints when warp (its optional GPU back end) is not installed.

Every module of the package that needs MJX imports it from here, so that no command or test starts with
"Failed to import warp". Errors still raise; only that printout of the import is dropped.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

__all__ = ["mjx"]
