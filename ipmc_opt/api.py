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

__all__ = ["renamed_keywords", "deprecated_keyword"]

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

