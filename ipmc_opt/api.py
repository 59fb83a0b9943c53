"""One API vocabulary: the shared argument names and their deprecation path.

The toolkit uses one name per concept everywhere: ``max_iter`` (iteration
cap), ``tol`` (tolerance), ``method`` (algorithm choice), ``random_state``
(an int seed or a numpy Generator), ``n_states`` (length of the
carried state) and a keyword-only ``dt`` (sampling period). Old names keep
working for a while through `renamed_keywords`, with a DeprecationWarning that
says what to write instead.
"""

from __future__ import annotations

import functools
import warnings
from typing import Any, Callable, TypeVar

__all__ = ["renamed_keywords", "deprecated_keyword", "deprecated_attribute", "integer_seed"]

F = TypeVar("F", bound=Callable[..., Any])


def deprecated_keyword(owner: str, old: str, new: str, stacklevel: int = 3) -> None:
    """Warn that keyword ``old`` of ``owner`` is now called ``new`` (DeprecationWarning).

    Parameters
    ----------
    owner : str
        Function or class name shown in the message.
    old, new : str
        The old and the new keyword.
    stacklevel : int
        Passed to `warnings.warn` (3 points at the caller of a decorated function).
    """
    warnings.warn(f"{owner}({old}=...) is deprecated; use {new}=... (the same meaning)", DeprecationWarning,
                  stacklevel=stacklevel)


def deprecated_attribute(owner: str, old: str, new: str, stacklevel: int = 3) -> None:
    """Warn that attribute ``old`` of ``owner`` is now called ``new`` (DeprecationWarning).

    Parameters
    ----------
    owner : str
        Class name shown in the message.
    old, new : str
        The old and the new attribute name.
    stacklevel : int
        Passed to `warnings.warn` (3 points at the code reading a property).
    """
    warnings.warn(f"{owner}.{old} is deprecated; use {owner}.{new} (the same value)", DeprecationWarning,
                  stacklevel=stacklevel)


def renamed_keywords(**renames: str) -> Callable[[F], F]:
    """Decorator: accept the old keyword names ``old=new`` with a DeprecationWarning.

    Giving both the old and the new name is a TypeError, as for any duplicate
    argument.

    Parameters
    ----------
    **renames : str
        ``old_name="new_name"`` pairs.

    Returns
    -------
    callable
        The decorator.

    Examples
    --------
    >>> @renamed_keywords(maxiter="max_iter")
    ... def solve(*, max_iter=10):
    ...     return max_iter
    >>> import warnings
    >>> with warnings.catch_warnings():
    ...     warnings.simplefilter("ignore")
    ...     solve(maxiter=3)
    3
    """

    def decorate(func: F) -> F:
        owner = func.__qualname__.removesuffix(".__init__")

        @functools.wraps(func)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            for old, new in renames.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(f"{owner}() got both {old}= (deprecated) and {new}=; give only {new}=")
                    deprecated_keyword(owner, old, new)
                    kwargs[new] = kwargs.pop(old)
            return func(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate


def integer_seed(random_state: Any, name: str = "random_state") -> int:
    """An integer seed >= 0 from ``random_state`` (an int, or a numpy Generator that one is drawn from).

    For code that derives several seeded streams (``seed``, ``seed + 1``, ...)
    and therefore needs the integer itself.

    Parameters
    ----------
    random_state : int or numpy.random.Generator
    name : str
        Name in the error message.

    Returns
    -------
    int

    Raises
    ------
    ipmc_opt.errors.InputError
        Anything else, or a negative integer.
    """
    import numpy as np

    from .errors import InputError

    if isinstance(random_state, np.random.Generator):
        return int(random_state.integers(0, 2**31 - 1))
    if isinstance(random_state, (bool, np.bool_)):
        raise InputError(f"{name} = {random_state!r} must be an integer >= 0 or a numpy.random.Generator")
    if not isinstance(random_state, (int, np.integer)):
        try:  # "3" from a command line or 3.0 from a JSON file
            value = float(random_state)
        except (TypeError, ValueError):
            value = float("nan")
        if not (value == value and value.is_integer()):
            raise InputError(f"{name} = {random_state!r} must be an integer >= 0 or a numpy.random.Generator")
        random_state = int(value)
    if random_state < 0:
        raise InputError(f"{name} = {random_state} must be >= 0")
    return int(random_state)
