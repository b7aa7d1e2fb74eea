"""Triton backend of distancenet_ops. Importing it registers the `triton` backend, or the reason it cannot run."""

from .. import _backends

try:
    from . import correlation  # noqa: F401  (registers itself)
except ImportError as error:  # no triton installed
    _backends.register(_backends.Backend("triton", ("cuda",), None, f"triton is not importable ({error})"))
