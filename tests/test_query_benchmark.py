"""The language-query benchmark's pieces (``uniffield.eval.queries``) and ``optim.trainable``."""

from __future__ import annotations

import numpy as np
import pytest

from uniffield.data.synthetic.layout import CLASS_NAMES, ObjectInfo
from uniffield.eval.queries import (
    PARAPHRASES,
    STRUCTURE,
    backprojected_features,
    box_distance,
    queries_for,
    rates,
    seen_objects,
    success,
)


def obj(cls: str, iid: int, lo, hi) -> ObjectInfo:
    return ObjectInfo(cls, CLASS_NAMES.index(cls), iid, np.array(lo, float), np.array(hi, float))


def test_every_object_class_has_three_paraphrases() -> None:
    objects = [c for c in CLASS_NAMES if c not in STRUCTURE]
    assert sorted(PARAPHRASES) == sorted(objects)
    for c, items in PARAPHRASES.items():
        assert len(items) == 3 and all(c not in text.split() for text, _ in items), c
        assert all(set(extra) <= set(CLASS_NAMES) for _, extra in items)
    qs = queries_for(["chair", "wall", "chair"])
    assert [q.kind for q in qs] == ["name", "paraphrase", "paraphrase", "paraphrase"]
    assert qs[0].targets == ("chair",) and ("sofa" in qs[2].targets)


def test_success_is_within_half_a_metre_of_an_instance_box() -> None:
    objects = [
        obj("chair", 5, [0, 0, 0], [0.5, 0.5, 1.0]),
        obj("cup", 6, [3, 3, 1], [3.1, 3.1, 1.1]),
    ]
    assert box_distance(np.array([0.2, 0.2, 0.5]), [0, 0, 0], [0.5, 0.5, 1.0]) == 0.0
    assert box_distance(np.array([0.5, 0.5, 1.3]), [0, 0, 0], [0.5, 0.5, 1.0]) == pytest.approx(0.3)
    assert success(np.array([0.9, 0.25, 0.5]), ("chair",), objects)  # 0.4 m from the box
    assert not success(np.array([1.1, 0.25, 0.5]), ("chair",), objects)  # 0.6 m
    assert not success(np.array([0.2, 0.2, 0.5]), ("cup",), objects)
    assert success(np.array([0.2, 0.2, 0.5]), ("cup", "chair"), objects)
    assert not success(None, ("chair",), objects)
    assert not success(np.zeros(3), ("sofa",), objects)  # no sofa in the scene
    r = rates([{"kind": "name", "success": True}, {"kind": "name", "success": False},
               {"kind": "paraphrase", "success": True}])  # fmt: skip
    assert r == {"name": 0.5, "name_n": 2, "paraphrase": 1.0, "paraphrase_n": 1}


def test_seen_objects_and_the_no_field_baseline() -> None:
    from uniffield import plugins
    from uniffield.teachers.label_embedding import LabelEmbeddingTeacher
    from uniffield.text.hashing import HashingTextEncoder

    scene = plugins.registries().build(
        "dataset", {"name": "synthetic", "split": "test", "scene": 0, "num_frames": 4,
                    "width": 64, "height": 48},
    )  # fmt: skip
    frames = [scene.get_frame(i) for i in range(len(scene))]
    seen = seen_objects(scene.objects(), frames)
    assert seen and all(o.class_name not in STRUCTURE for o in seen)
    ids = set(np.unique(np.concatenate([f.instances.ravel() for f in frames])))
    assert {o.instance_id for o in seen} <= ids
    teacher = LabelEmbeddingTeacher(HashingTextEncoder(dim=16), scene.class_names(), patch=1)
    pts, feats = backprojected_features(frames[:1], teacher, stride=2)
    f = frames[0]
    assert len(pts) == int((f.depth[::2, ::2] > 0).sum()) and feats.shape == (len(pts), 16)
    # with patch 1 each point carries its own pixel's class embedding, so a point inside an
    # object's box has that object's class embedding
    table = teacher.table()
    o = max(seen, key=lambda o: np.prod(o.bbox_max - o.bbox_min))
    inside = np.all((pts > o.bbox_min + 0.02) & (pts < o.bbox_max - 0.02), axis=1)
    if inside.any():
        cos = feats[inside] @ table[o.class_id] / np.linalg.norm(table[o.class_id])
        assert np.median(cos) > 0.99


def test_trainable_freezes_the_rest() -> None:
    import torch

    from uniffield.errors import ConfigError
    from uniffield.training.module import freeze_except

    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Dropout(0.5), torch.nn.Linear(2, 1))
    assert freeze_except(model, ["2"]) == ["2"]
    assert [p.requires_grad for p in model.parameters()] == [False, False, True, True]
    assert freeze_except(model, None) is None
    with pytest.raises(ConfigError, match="names no parameter"):
        freeze_except(model, ["3"])


def test_bench_teacher_grid_options() -> None:
    """``bench/query.py``'s teacher options: the label teacher at a 640-pixel reference by
    default, its own pixels with 0, a patch on top; other teachers get no reference width."""
    import importlib.util
    from pathlib import Path
    from types import SimpleNamespace

    from omegaconf import OmegaConf

    path = Path(__file__).resolve().parents[1] / "bench" / "query.py"
    spec = importlib.util.spec_from_file_location("bench_query", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    label = SimpleNamespace(config=OmegaConf.create({"teacher": {"name": "label_embedding"}}))
    onnx = SimpleNamespace(config=OmegaConf.create({"teacher": {"name": "maskclip_onnx"}}))

    def args(*argv: str) -> SimpleNamespace:
        a = {"teacher_patch": None, "teacher_reference_width": 640}
        for item in argv:
            k, v = item.split("=")
            a[k] = int(v)
        return SimpleNamespace(**a)

    assert bench.teacher_override(args(), label) == {"reference_width": 640}
    assert bench.teacher_override(args("teacher_reference_width=0"), label) == {
        "reference_width": None
    }
    assert bench.teacher_override(args("teacher_patch=8"), label) == {
        "patch": 8, "reference_width": 640,
    }  # fmt: skip
    assert bench.teacher_override(args(), onnx) == {}
    assert "640" in bench.teacher_label(args())
    assert "frame pixels" in bench.teacher_label(args("teacher_reference_width=0"))
