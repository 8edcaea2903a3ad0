"""Components by name: one :class:`Registry` type for every kind a world, a command or a result names.

The five kinds -- robot controllers, scenarios, pedestrian models, training methods and episode
metrics -- each keep one registry, and a name resolves in all of them the same way:

1. a name registered in the process (:meth:`Registry.register`: the package's own components,
   and whatever a user's code adds before it builds a world);
2. an installed plug-in: an entry point of the registry's group (``marl_crowd.controllers``,
   ``marl_crowd.scenarios``, ``marl_crowd.pedestrians``, ``marl_crowd.methods``,
   ``marl_crowd.metrics``), declared by any installed distribution, e.g. in its ``pyproject.toml``::

       [project.entry-points."marl_crowd.scenarios"]
       warehouse = "my_pkg.scenarios:Warehouse"

   The group is read once, when a name is first looked up; an entry point's module is imported
   when its name is first used, and the object it gives is checked and registered then (a
   registered name wins over an entry point of the same name: a plug-in cannot replace a built-in);
3. where the registry allows it (``imports=True``; the controllers, as before), an import path
   ``"package.module:attribute"`` (:func:`resolve_import_path`).

An import path runs the code it names, so only the registries that already took one allow it; an
entry point is code a user installed, the trust a ``pip install`` already gives. The viewer's
browser is held to the names its command line offered (:mod:`marl_crowd.viewer.access`).

A registry is a mapping of its names (the registered ones, then the plug-ins'), so ``name in
SCENARIOS``, ``sorted(METHODS)`` and ``CONTROLLERS[name]`` read as they did when the registries
were dicts. This module lives in ``marl_crowd.policies`` and imports nothing of the package: the
controllers' registry (``marl_crowd.policies.robots``) may use it, and so may every module of
``marl_crowd`` (docs/design.md, the imports rule).
"""

from __future__ import annotations

import ast
import difflib
import importlib
import importlib.metadata
import os
import sys
from collections.abc import Callable, Iterator, MutableMapping
from typing import Any, Generic, TypeVar

T = TypeVar("T")

#: The entry-point group of each kind.
ENTRY_POINT_GROUPS = {
    "controller": "marl_crowd.controllers",
    "scenario": "marl_crowd.scenarios",
    "pedestrian model": "marl_crowd.pedestrians",
    "method": "marl_crowd.methods",
    "metric": "marl_crowd.metrics",
}


def resolve_import_path(path: str, kind: str = "controller") -> Any:
    """The object ``"package.module:attribute"`` names; a clear error (naming the ``kind`` it was
    asked for) when it does not exist.

    The current folder is importable while the module is imported, as under ``python -m``: a
    script's own folder, not the one it runs in, heads ``sys.path``, so ``my_module.py`` beside the
    user would otherwise need ``PYTHONPATH``."""
    module_name, _, attribute = path.partition(":")
    if not module_name or not attribute:
        raise ValueError(f"an import path must look like 'package.module:Name', got {path!r}")
    folder = os.getcwd()
    added = folder not in sys.path
    if added:
        sys.path.insert(0, folder)
    try:
        importlib.invalidate_caches()  # a module written since the interpreter started is found too
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"{kind} {path!r}: cannot import module {module_name!r} ({error})") from error
    finally:
        if added:
            sys.path.remove(folder)
    try:
        return getattr(module, attribute)
    except AttributeError:
        raise ValueError(f"{kind} {path!r}: module {module_name!r} has no attribute {attribute!r}") from None


def split_options(spec: str, kind: str) -> tuple[str, dict[str, Any]]:
    """A name with options in brackets, ``"name[key=value,...]"`` -> ``("name", {key: value})``; the
    values are Python literals where they parse as one, strings otherwise; the trailing brackets
    are the options (``"a[x=1]+sf[y=2]"``: ``+sf``'s). ``kind`` names the component in errors."""
    if not (isinstance(spec, str) and spec.endswith("]") and "[" in spec):
        return spec, {}
    base, _, inside = spec[:-1].rpartition("[")
    options: dict[str, Any] = {}
    for item in filter(None, (part.strip() for part in inside.split(","))):
        key, equals, text = item.partition("=")
        if not equals or not key.strip().isidentifier():
            raise ValueError(f"{kind} {spec!r}: options in brackets are key=value pairs, got {item!r}")
        try:
            options[key.strip()] = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            options[key.strip()] = text.strip()
    return base, options


class Registry(MutableMapping[str, T], Generic[T]):
    """Components of one ``kind`` by name (see the module docstring).

    Args:
        kind: what an entry is, for messages (``"scenario"``); it picks the entry-point group
            (:data:`ENTRY_POINT_GROUPS`) unless ``group`` is given.
        check: ``check(name, obj)`` raises (ValueError or TypeError, naming the component) unless
            ``obj`` is a valid entry. Every entry passes it: registered, loaded from a plug-in or
            imported.
        name_rule: ``(allowed, description)``: ``allowed(name)`` is True for a name that may be
            registered (always a non-empty string without ``:``), ``description`` says which.
        imports: whether :meth:`resolve` takes an import path ``"package.module:attribute"``.
        entries: the package's own components.
    """

    def __init__(
        self,
        kind: str,
        check: Callable[[str, Any], Any] | None = None,
        *,
        name_rule: tuple[Callable[[str], bool], str] | None = None,
        imports: bool = False,
        group: str | None = None,
        entries: dict[str, T] | None = None,
    ) -> None:
        self.kind, self.imports = kind, imports
        self.group = group if group is not None else ENTRY_POINT_GROUPS[kind]
        self.check, self._name_rule = check, name_rule
        self._entries: dict[str, T] = {}
        self._plugins: dict[str, importlib.metadata.EntryPoint] | None = None  # read on first use
        for name, obj in (entries or {}).items():
            self.register(name, obj)

    # ------------------------------------------------------------------ adding

    def register(self, name: str, obj: T, overwrite: bool = False) -> None:
        """Make ``name`` resolve to ``obj``; a ValueError if ``name`` is taken (unless ``overwrite``)
        or not a valid name, and whatever the registry's check raises for ``obj``."""
        allowed, description = self._name_rule or (lambda name: True, "a non-empty string without ':'")
        if not (isinstance(name, str) and name and ":" not in name and allowed(name)):
            raise ValueError(f"a {self.kind} name must be {description}, got {name!r}")
        if name in self._entries and not overwrite:
            raise ValueError(f"{self.kind} {name!r} is already registered; pass overwrite=True to replace it")
        self._entries[name] = self._checked(name, obj)

    def _checked(self, name: str, obj: Any) -> T:
        if self.check is not None:
            self.check(name, obj)
        return obj

    # ------------------------------------------------------------------ looking up

    def plugins(self) -> dict[str, importlib.metadata.EntryPoint]:
        """The entry points of this registry's group, by name (read once)."""
        if self._plugins is None:
            self._plugins = {point.name: point for point in importlib.metadata.entry_points(group=self.group)}
        return self._plugins

    def names(self) -> list[str]:
        """Every name: the registered ones, in the order registered, then the plug-ins' not yet loaded."""
        return [*self._entries, *(name for name in self.plugins() if name not in self._entries)]

    def resolve(self, spec: str) -> T:
        """The component ``spec`` names: a registered name, an installed plug-in's entry point, or
        (where :attr:`imports` allows) an import path ``"package.module:attribute"``.

        Raises:
            ValueError naming the known names (and the close ones) when there is none.
        """
        if isinstance(spec, str) and spec in self._entries:
            return self._entries[spec]
        if isinstance(spec, str) and spec in self.plugins():
            return self._load(spec)
        if self.imports and isinstance(spec, str) and ":" in spec:
            return self._checked(spec, resolve_import_path(spec, self.kind))
        raise ValueError(self.unknown(spec))

    def _load(self, name: str) -> T:
        point = self.plugins()[name]
        try:
            obj = point.load()
        except Exception as error:  # a broken plug-in: say which distribution's entry point failed
            raise ValueError(
                f"{self.kind} {name!r}: the plug-in's entry point {point.value!r} (group {self.group}) does not "
                f"load: {type(error).__name__}: {error}"
            ) from error
        self._entries[name] = self._checked(name, obj)
        return self._entries[name]

    def unknown(self, spec: Any) -> str:
        """The message for a ``spec`` that names nothing here."""
        names = self.names()
        close = difflib.get_close_matches(spec, names, n=1) if isinstance(spec, str) else []
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        imports = ", or an import path 'package.module:Name'" if self.imports else ""
        return (
            f"unknown {self.kind} {spec!r}{hint}; known: {', '.join(names) or 'none'}{imports} "
            f"(plug-ins add names through the entry-point group {self.group!r})"
        )

    # ------------------------------------------------------------------ the mapping

    def __getitem__(self, name: str) -> T:
        if name in self._entries:
            return self._entries[name]
        if isinstance(name, str) and name in self.plugins():
            return self._load(name)
        raise KeyError(name)

    def __setitem__(self, name: str, obj: T) -> None:
        self.register(name, obj, overwrite=True)

    def __delitem__(self, name: str) -> None:
        # a plug-in's name goes too, so that clear() leaves nothing to look up
        found = self._entries.pop(name, None) is not None
        found = self.plugins().pop(name, None) is not None or found
        if not found:
            raise KeyError(name)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and (name in self._entries or name in self.plugins())

    def clear(self) -> None:
        self._entries.clear()
        self._plugins = {}  # forgotten too, without loading them

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()})"
