"""Semantic class ids: BEHAVIOR's md5 rule for any class name, no category list shipped."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Dict, Iterable, Optional, Union


def semantic_class_id(name: str) -> int:
    """``int(md5(name).hexdigest(), 16) % 2**31``, the id BEHAVIOR gives a class name."""
    if not isinstance(name, str):
        raise TypeError(f"name: expected a class name string, got {type(name).__name__}")
    return int(hashlib.md5(name.encode()).hexdigest(), 16) % (2**31)


class SemanticClassIds(dict):
    """{class name: id} that answers for every name by the md5 rule and remembers what it was
    asked, so ``semantic_class_id_to_name`` can name those ids back.

    ``name in ids`` is True for every string: every name has an id. Iteration and ``len``
    cover the names looked up or registered so far.
    """

    def __missing__(self, name):
        value = semantic_class_id(name)
        self[name] = value
        return value

    def __contains__(self, name) -> bool:
        return isinstance(name, str)

    def get(self, name: object, default: Optional[int] = None) -> Optional[int]:
        return self[name] if isinstance(name, str) else default


class StrictSemanticClassIds(Mapping):
    """{class name: id} over the special classes and the registered names only: any other name
    raises KeyError, as OmniGibson's dict (built from the dataset's category list) does."""

    def __getitem__(self, name):
        if name not in _REGISTERED:
            raise KeyError(f"semantic class {name!r} is not registered (register_semantic_class_names adds it; "
                           f"semantic_class_name_to_id() gives every name its md5 id)")
        return _IDS[name]

    def __iter__(self):
        return iter(sorted(_REGISTERED))

    def __len__(self) -> int:
        return len(_REGISTERED)


# the special classes BEHAVIOR always has
SPECIAL_CLASSES = ("agent", "background", "light", "object", "unlabelled")
_IDS = SemanticClassIds()
_REGISTERED = set()  # the special classes and register_semantic_class_names' names: the strict view's keys
_STRICT = StrictSemanticClassIds()


def _register(names) -> None:
    # a lone string is one class name, never the characters of one
    if isinstance(names, str):
        names = [names]
    try:
        names = list(names)
    except TypeError:
        raise TypeError(f"names: expected a class name or an iterable of class names, got "
                        f"{type(names).__name__}") from None
    for i, name in enumerate(names):
        if not isinstance(name, str):
            raise TypeError(f"names[{i}]: expected a class name string, got {type(name).__name__}")
    for name in names:
        _IDS[name]
        _REGISTERED.add(name)


_register(SPECIAL_CLASSES)


def semantic_class_name_to_id(strict: bool = False) -> Mapping[str, int]:
    """The process-wide {class name: id} mapping.

    ``strict=False`` (default): every name has its md5 id (``SemanticClassIds``), since no
    category list ships with warp-obs. ``strict=True``: OmniGibson's behaviour, a KeyError for
    a name that is neither a special class nor registered (``register_semantic_class_names``).
    """
    if not isinstance(strict, bool):
        raise TypeError(f"strict: expected a bool, got {type(strict).__name__}")
    return _STRICT if strict else _IDS


def register_semantic_class_names(names: Union[str, Iterable[str]]) -> None:
    """Add class names (e.g. BEHAVIOR's category list; a lone string is one name) so their ids
    can be named back and the strict lookup knows them."""
    _register(names)


def semantic_class_id_to_name(names: Optional[Union[str, Iterable[str]]] = None) -> Dict[int, str]:
    """{id: class name} for the names looked up or registered so far, plus ``names``."""
    if names is not None:
        _register(names)
    return {v: k for k, v in dict.items(_IDS)}
