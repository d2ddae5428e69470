"""MJX tasks with images rendered in JAX (`registry` lists them).

MJX's optional Warp backend prints "Failed to import warp" on stdout when Warp is not
installed; wmplan never uses that backend, so the first import of `mujoco.mjx` (here, before
any task module) runs with stdout silenced. Errors still raise.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
