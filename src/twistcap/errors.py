"""Error types. The CLI turns any :class:`TwistcapError` into one line and exit code 2."""

from __future__ import annotations


class TwistcapError(Exception):
    """Base class of every error twistcap raises on purpose."""


class InputError(TwistcapError):
    """A bad file, folder, field or parameter. The message names it."""


class ShapeError(TwistcapError, ValueError):
    """An array argument has the wrong shape or dtype.

    Parameters
    ----------
    name
        Argument name, as the caller spelled it.
    expected
        Expected shape as text, e.g. ``"(H, W, 3)"``.
    actual
        The shape (or dtype) that was given.
    """

    def __init__(self, name: str, expected: str, actual: object) -> None:
        self.name = name
        self.expected = expected
        self.actual = actual
        super().__init__(f"{name}: expected {expected}, got {actual}")


def check_shape(name: str, array: object, expected: tuple[int | None, ...], *, dtype: object = None) -> None:
    """Raise :class:`ShapeError` unless ``array`` has ``expected`` shape (None = any size) and dtype.

    >>> import numpy as np
    >>> check_shape("points", np.zeros((4, 3)), (None, 3))
    >>> check_shape("points", np.zeros((4, 2)), (None, 3))
    Traceback (most recent call last):
    ...
    twistcap.errors.ShapeError: points: expected (N, 3), got (4, 2)
    """
    import numpy as np

    if not isinstance(array, np.ndarray):
        raise ShapeError(name, "a NumPy array", type(array).__name__)
    letters = iter("NMKLJ")
    text = "(" + ", ".join(str(e) if e is not None else next(letters) for e in expected) + ")"
    if array.ndim != len(expected) or any(e is not None and e != a for e, a in zip(expected, array.shape)):
        raise ShapeError(name, text, tuple(array.shape))
    if dtype is not None and array.dtype != np.dtype(dtype):
        raise ShapeError(name, f"dtype {np.dtype(dtype)}", str(array.dtype))


class TwistcapWarning(UserWarning):
    """Something odd but recoverable in the input (e.g. a gap in frame numbering)."""
