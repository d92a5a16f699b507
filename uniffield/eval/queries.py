"""The language-query benchmark (``bench/query.py``, issue 14): top-1 localisation on synthetic
scenes with exact instance ground truth.

For every object class seen in a scene's reference frames, the class name and paraphrases
(:data:`PARAPHRASES`: a synonym, a use, an appearance) are queried; a query succeeds when its
top cluster's centre lies within :data:`SUCCESS_RADIUS` of an instance of an accepted class
(the distance to the instance's axis-aligned box, 0 inside it). The no-field baseline scores
the same queries on the teacher's 2D features of the reference frames, back-projected with
their depth (:func:`backprojected_features`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: a top cluster centre this close to an instance's box (metres) is a success
SUCCESS_RADIUS = 0.5
#: classes that are not objects (not queried)
STRUCTURE = ("wall", "floor", "ceiling")
#: pixels of an instance in some reference frame for it to count as seen
MIN_PIXELS = 20

#: per class: (paraphrase, other classes it may rightly find); a synonym, a use, an appearance
PARAPHRASES: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "door": [("doorway", ()), ("where you leave the room", ()),
             ("a tall flat panel in the wall", ())],
    "window": [("glass pane", ()), ("something to look outside through", ()),
               ("a bright rectangle in the wall", ("picture",))],
    "table": [("a dining surface", ("desk",)), ("something to put plates on", ("desk",)),
              ("a flat top on four legs", ("desk",))],
    "chair": [("seat", ("sofa",)), ("something to sit on", ("sofa",)),
              ("a small seat with a backrest", ())],
    "sofa": [("couch", ()), ("a place to lounge", ("bed",)), ("a long padded seat", ())],
    "bed": [("mattress", ()), ("somewhere to sleep", ()), ("a large low padded rectangle", ())],
    "shelf": [("bookcase", ()), ("something to store books on", ("cabinet",)),
              ("stacked horizontal boards", ())],
    "cabinet": [("cupboard", ()), ("storage with doors", ("shelf",)),
                ("a closed box of drawers", ())],
    "desk": [("writing table", ("table",)), ("where you work on a computer", ("table",)),
             ("a work table", ("table",))],
    "lamp": [("light", ()), ("something that lights the room", ()),
             ("a shade on a thin stand", ())],
    "monitor": [("computer screen", ()), ("a display to watch", ()), ("a dark flat screen", ())],
    "plant": [("houseplant", ()), ("something green that grows", ()), ("leaves in a pot", ())],
    "bottle": [("flask", ()), ("something to pour drinks from", ()),
               ("a narrow container with a neck", ("vase",))],
    "cup": [("mug", ()), ("something to drink coffee from", ()),
            ("a small round container with a handle", ())],
    "book": [("novel", ()), ("something to read", ()), ("a small thick rectangle", ())],
    "box": [("carton", ()), ("something to pack things in", ()), ("a cardboard cube", ())],
    "picture": [("painting", ()), ("art hanging on the wall", ()), ("a framed image", ())],
    "pillow": [("cushion", ()), ("something to rest your head on", ()), ("a soft small pad", ())],
    "bin": [("trash can", ()), ("where rubbish goes", ()),
            ("a round container on the floor", ())],
    "bowl": [("dish", ()), ("something to eat soup from", ()),
             ("a round open container", ("cup",))],
    "vase": [("flower pot", ("plant",)), ("something to hold flowers", ("plant",)),
             ("a tall decorative jar", ())],
    "ball": [("sphere", ()), ("a toy to throw", ()), ("a round object", ())],
    "radiator": [("heater", ()), ("something that warms the room", ()),
                 ("a ribbed metal panel under the window", ())],
}  # fmt: skip


@dataclass(frozen=True)
class Query:
    """One benchmark query: its text, the classes it may find, and its kind."""

    text: str
    targets: tuple[str, ...]
    kind: str  # "name" or "paraphrase"
    cls: str


def queries_for(classes: Iterable[str]) -> list[Query]:
    """The class names and paraphrases of ``classes`` (object classes only)."""
    out = []
    for c in sorted(set(classes) - set(STRUCTURE)):
        out.append(Query(c, (c,), "name", c))
        for text, extra in PARAPHRASES.get(c, []):
            out.append(Query(text, (c, *extra), "paraphrase", c))
    return out


def seen_objects(objects: Sequence[Any], frames: Iterable[Any]) -> list[Any]:
    """The objects with at least :data:`MIN_PIXELS` pixels in some frame's instance map."""
    seen: set[int] = set()
    for f in frames:
        if f.instances is None:
            continue
        ids, counts = np.unique(f.instances, return_counts=True)
        seen |= {int(i) for i, c in zip(ids, counts, strict=True) if c >= MIN_PIXELS}
    return [o for o in objects if o.instance_id in seen and o.class_name not in STRUCTURE]


def box_distance(point: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance from ``point`` to the box ``[lo, hi]`` (0 inside)."""
    p = np.asarray(point, np.float64)
    gap = np.maximum(0.0, np.maximum(np.asarray(lo) - p, p - np.asarray(hi)))
    return float(np.linalg.norm(gap))


def success(centre: np.ndarray | None, targets: Sequence[str], objects: Sequence[Any]) -> bool:
    """Whether ``centre`` lies within :data:`SUCCESS_RADIUS` of an object of ``targets``."""
    if centre is None:
        return False
    d = [box_distance(centre, o.bbox_min, o.bbox_max) for o in objects if o.class_name in targets]
    return bool(d) and min(d) <= SUCCESS_RADIUS


def backprojected_features(
    frames: Iterable[Any], teacher: Any, stride: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """The no-field baseline's points: every ``stride``-th valid depth pixel of each frame in
    world coordinates, with the teacher's feature where it projects into the colour image
    (:func:`uniffield.field.semantic.frame_feature_points`).

    Returns:
        ``(points (N, 3) float64, features (N, D) float32)``.
    """
    from uniffield.field.semantic import frame_feature_points

    pts, feats = [], []
    for f in frames:
        p, x = frame_feature_points(f, teacher, stride)
        pts.append(p.numpy().astype(np.float64))
        feats.append(x.numpy())
    return np.concatenate(pts), np.concatenate(feats)


def rates(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success rates of names and paraphrases over ``rows`` (``{"kind", "success"}``)."""
    out: dict[str, Any] = {}
    for kind in ("name", "paraphrase"):
        r = [bool(x["success"]) for x in rows if x["kind"] == kind]
        out[kind] = float(np.mean(r)) if r else float("nan")
        out[f"{kind}_n"] = len(r)
    return out
