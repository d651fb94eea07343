"""Old public names kept working for one release, each with a `DeprecationWarning` that names its
replacement (the vocabulary: docs/library.md § Vocabulary).

- `renamed(old="new")`: a function or constructor that also takes a keyword's old name;
- `alias("new", "old")`: a read-only property for a field's old name;
- `moved(old_module, new_module)`: the `__getattr__` of a module left at an old path.
"""

from __future__ import annotations

import functools
import importlib
import warnings


def warn(message: str, stacklevel: int = 3) -> None:
    warnings.warn(message, DeprecationWarning, stacklevel=stacklevel)


def renamed(**old_to_new: str):
    """Decorate a function so that it takes `old=` as its parameter `new` (and warns)."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            for old, new in old_to_new.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(f"{fn.__qualname__}: got both {old!r} (old) and {new!r}")
                    warn(f"{fn.__qualname__}: {old!r} is deprecated; use {new!r}")
                    kwargs[new] = kwargs.pop(old)
            return fn(*args, **kwargs)

        return inner

    return wrap


def alias(new: str, old: str) -> property:
    """A read-only property `old` that warns and returns the field `new`."""

    def get(self):
        warn(f"{type(self).__name__}.{old} is deprecated; use .{new}")
        return getattr(self, new)

    return property(get, doc=f"Deprecated: use `{new}`.")


def rename_fields(cls, **old_to_new: str):
    """A dataclass whose fields were renamed: old names as read-only properties and as keywords
    of its constructor, for one release."""
    for old, new in old_to_new.items():
        setattr(cls, old, alias(new, old))
    cls.__init__ = renamed(**old_to_new)(cls.__init__)
    return cls


def moved(old: str, new: str):
    """The module `__getattr__` for a module moved from `old` to `new`."""

    def __getattr__(name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        warn(f"{old} is deprecated; import {name} from {new}")
        return getattr(importlib.import_module(new), name)

    return __getattr__
