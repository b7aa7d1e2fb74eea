"""Triton backend of distancenet_ops. Importing it registers the `triton` backend, or the reason it cannot run.

A missing triton package is an expected state (CPU-only installs) and only recorded; any other error while
importing the backend is a bug in it, so it is recorded with its type and message and also warned about.
"""

import warnings

from .. import _backends


def _register_unavailable(reason: str) -> None:
    _backends.register(_backends.Backend("triton", ("cuda",), None, reason))


try:
    import triton  # noqa: F401
except ImportError as error:
    _register_unavailable("triton is not installed" if error.name == "triton" else
                          f"triton is installed but cannot be imported ({type(error).__name__}: {error})")
else:
    try:
        from . import correlation  # noqa: F401  (registers itself)
    except Exception as error:  # a bug in the backend must be visible, but must not break `import distancenet_ops`
        reason = f"the triton backend failed to import ({type(error).__name__}: {error})"
        _register_unavailable(reason)
        warnings.warn(f"distancenet_ops: {reason}", RuntimeWarning, stacklevel=2)
