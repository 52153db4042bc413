"""NYU40 class table and the id conventions shared by every stage.

Ids: 0 = none / ignore, 1..40 = NYU40 classes, 41.. = novel classes found in a scene.
The network's output channel ``i`` predicts id ``i + 1``.
"""

from __future__ import annotations

import numpy as np

NYU40_NAMES: tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror",
    "floor mat", "clothes", "ceiling", "books", "refrigerator", "television", "paper", "towel",
    "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink", "lamp",
    "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
)
NUM_CLASSES = 40
IGNORE_ID = 0
FIRST_NOVEL_ID = NUM_CLASSES + 1
# The outlier classes the base model never sees in training (as in the paper).
NOVEL_CLASS_IDS: tuple[int, ...] = (25, 23, 27)  # television, books, towel


def class_name(label_id: int) -> str:
    """Human name of an id: NYU40 name, ``c<k>`` for the k-th novel class, ``none`` for 0."""
    if label_id == IGNORE_ID:
        return "none"
    if 1 <= label_id <= NUM_CLASSES:
        return NYU40_NAMES[label_id - 1]
    return f"c{label_id - NUM_CLASSES}"


def nyu40_id(name: str) -> int:
    """NYU40 id of a class name (raises ``KeyError`` naming the unknown class)."""
    try:
        return NYU40_NAMES.index(name) + 1
    except ValueError:
        raise KeyError(f"unknown NYU40 class name {name!r}") from None


def palette(n: int = 256, seed: int = 7) -> np.ndarray:
    """Fixed colour per id (uint8, ``n x 3``); id 0 is black, so ignore shows as black."""
    rng = np.random.default_rng(seed)
    colours = rng.integers(40, 255, size=(n, 3), dtype=np.uint8)
    colours[0] = 0
    return colours
