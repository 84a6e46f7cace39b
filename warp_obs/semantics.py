"""Semantic class ids: BEHAVIOR's md5 rule for any class name, no category list shipped."""

from __future__ import annotations

import hashlib
from typing import Dict, Iterable, Optional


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


# the special classes BEHAVIOR always has
SPECIAL_CLASSES = ("agent", "background", "light", "object", "unlabelled")
_IDS = SemanticClassIds()
for _name in SPECIAL_CLASSES:
    _IDS[_name]


def semantic_class_name_to_id() -> SemanticClassIds:
    """The process-wide {class name: id} mapping (see ``SemanticClassIds``)."""
    return _IDS


def register_semantic_class_names(names: Iterable[str]) -> None:
    """Add class names (e.g. BEHAVIOR's category list) so their ids can be named back."""
    for name in names:
        _IDS[name]


def semantic_class_id_to_name(names: Optional[Iterable[str]] = None) -> Dict[int, str]:
    """{id: class name} for the names looked up or registered so far, plus ``names``."""
    if names is not None:
        register_semantic_class_names(names)
    return {v: k for k, v in dict.items(_IDS)}
