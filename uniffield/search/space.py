"""Embedding spaces: which text encoder can query a field's features.

Every teacher declares the space of its features (``minilm-l6`` for the label-embedding teacher
with MiniLM, ``clip-vit-b16`` for MaskCLIP, ``dino-vits14`` for DINO, which is visual-only), and
every text encoder the space it encodes into. A text query needs the two to be the same; a
visual-only space is queried by example (a 3D point's feature as the query).
"""

from __future__ import annotations

from typing import Any

from uniffield.errors import ConfigError, InputError


def space_of(component: Any) -> str:
    """The embedding space a teacher or text encoder declares (its class name without one)."""
    space = getattr(component, "space", None)
    return str(space) if space else type(component).__name__


def is_visual_only(teacher: Any) -> bool:
    """Whether no text encoder shares ``teacher``'s space (DINO): its metadata says so, or the
    space is a DINO one."""
    meta = getattr(teacher, "metadata", None)
    if isinstance(meta, dict) and meta.get("visual_only"):
        return True
    return space_of(teacher).startswith("dino")


def teacher_name(field: Any) -> str:
    cfg = (field.config or {}).get("teacher") if field.config else None
    if isinstance(cfg, dict):
        return str(cfg.get("name", "none"))
    return str(cfg or "none")


def field_teacher(field: Any, where: str = "field") -> Any:
    """The teacher ``field`` was distilled from, built from its config (cheap: no model is
    opened), with what it needs for queries (its space, its text encoder).

    Raises:
        InputError: when the field has no feature head, or its config names no teacher.
    """
    from uniffield import plugins

    if not getattr(field.model, "feature_dim", 0):
        raise InputError(
            f"{where} has no feature head (it was trained without a teacher): language queries "
            "need a field distilled from one (teacher=label_embedding, maskclip_onnx, dino_onnx)"
        )
    cfg = (field.config or {}).get("teacher") if field.config else None
    name = cfg.get("name") if isinstance(cfg, dict) else cfg
    if not cfg or name in (None, "none"):
        raise InputError(f"{where}: its config names no teacher, so its feature space is unknown")
    return plugins.registries().build("teacher", dict(cfg) if isinstance(cfg, dict) else cfg)


def check_space(teacher: Any, encoder: Any, where: str, encoder_name: str) -> None:
    """A :class:`ConfigError` naming both spaces when ``encoder`` does not encode into
    ``teacher``'s space."""
    want, have = space_of(teacher), space_of(encoder)
    if want != have:
        raise ConfigError(
            f"text_encoder={encoder_name} encodes space {have!r}, but {where} was distilled from "
            f"teacher={getattr(teacher, 'name', type(teacher).__name__)} (space {want!r}); "
            "use text_encoder=auto (the teacher's own) or one of that space"
        )


def text_encoder_for(field: Any, spec: Any = "auto", where: str = "field") -> Any:
    """The text encoder that queries ``field``: ``auto`` (or ``None``) the teacher's own (the
    label-embedding teacher's encoder with its prompt; MaskCLIP's exported text tower), or a
    registered name / config node, checked to share the teacher's space.

    Raises:
        InputError: a field without a feature head or teacher; a visual-only teacher.
        ConfigError: an encoder of another space, or none known for the teacher.
    """
    from uniffield import plugins

    teacher = field_teacher(field, where)
    tname = getattr(teacher, "name", None) or teacher_name(field)
    if spec in (None, "auto"):
        own = getattr(teacher, "text_encoder", None)
        if own is not None:
            return own
        if is_visual_only(teacher):
            raise InputError(
                f"{where} was distilled from teacher={tname}, whose space "
                f"{space_of(teacher)!r} is visual-only: no text encoder shares it; query by "
                "example instead (example=[x, y, z], a point whose feature is the query)"
            )
        text_model = getattr(teacher, "text_model", None)
        if text_model is not None and text_model.is_file():
            from uniffield.text.onnx_clip import OnnxClipTextEncoder

            return OnnxClipTextEncoder(text_model)
        raise ConfigError(
            f"{where} was distilled from teacher={tname} (space {space_of(teacher)!r}) and no "
            "text encoder of that space is known; set text_encoder=onnx_clip_text "
            "text_encoder.path=<the exported text tower>"
        )
    node = {"name": spec} if isinstance(spec, str) else dict(spec)
    if node.get("name") in (None, "none"):
        raise ConfigError("a text query needs a text encoder; text_encoder=none has none")
    encoder = plugins.registries().build("text_encoder", node)
    check_space(teacher, encoder, where, str(node.get("name")))
    return encoder


def check_teacher(field: Any, expected: Any, where: str = "field") -> None:
    """``expected`` (a teacher name or config node the user expects ``field`` to come from):
    a :class:`InputError` naming both when the field was distilled from another teacher
    (another name, or the same name in another space)."""
    from uniffield import plugins

    if expected in (None, "", "any"):
        return
    teacher = field_teacher(field, where)
    node = {"name": expected} if isinstance(expected, str) else dict(expected)
    mine = teacher_name(field)
    theirs = plugins.registries().build("teacher", node)
    if node.get("name") != mine or space_of(theirs) != space_of(teacher):
        raise InputError(
            f"{where} was distilled from teacher={mine} (space {space_of(teacher)!r}), not "
            f"teacher={node.get('name')} (space {space_of(theirs)!r})"
        )
