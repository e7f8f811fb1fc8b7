"""A name registry, shared by the model structures (models) and the problems (problems)."""
from __future__ import annotations


class UnknownNameError(KeyError):
    """An unknown registered name; the message lists the registered ones."""

    def __str__(self):
        return self.args[0]


def _same_definition(a, b) -> bool:
    """The same definition loaded twice (a plugin file imported again, a notebook cell re-run): same qualified
    name from the same source file. Re-registering it replaces the old object instead of failing."""
    import inspect

    try:
        return a.__qualname__ == b.__qualname__ and inspect.getsourcefile(a) == inspect.getsourcefile(b)
    except (TypeError, AttributeError):
        return False


class Registry:
    """name -> object, filled by a decorator; a duplicate name is an error, an unknown one lists the known."""

    def __init__(self, kind: str, error: type = UnknownNameError, attribute: str = "registered_name"):
        self.kind, self.error, self.attribute = kind, error, attribute
        self._items: dict = {}

    def register(self, name: str):
        def deco(obj):
            old = self._items.get(name)
            if old is not None and old is not obj and not _same_definition(old, obj):
                raise ValueError(f"{self.kind} '{name}' is already registered ({old.__module__})")
            setattr(obj, self.attribute, name)
            self._items[name] = obj
            return obj

        return deco

    def get(self, name: str):
        try:
            return self._items[name]
        except KeyError:
            raise self.error(f"unknown {self.kind} '{name}'; registered: {', '.join(self.names())}") from None

    def names(self) -> list[str]:
        return sorted(self._items)
