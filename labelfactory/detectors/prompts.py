"""Text prompts built from the class vocabulary.

Class names are humanised (``"traffic_cone"`` -> ``"traffic cone"``) unless a name override is
given (e.g. ``{"pedestrian": "person"}``), then put into templates such as
``"a photo of a {name}"``. OWL-style detectors take one query per (class, template) and report the
query index of each box; Grounding DINO takes one caption ``"a car. a truck. ..."`` and reports a
score per text token, so the caption records where each class name sits in it.
"""

from __future__ import annotations

from dataclasses import dataclass

from labelfactory.classes import NUSCENES, Vocabulary
from labelfactory.errors import ConfigError

NAME_FIELD = "{name}"


def humanize(class_name: str) -> str:
    """``"construction_vehicle"`` -> ``"construction vehicle"``."""
    return class_name.replace("_", " ").strip()


def check_template(template: str, key: str) -> str:
    """Return ``template`` if it holds exactly one ``{name}`` and no other field."""
    rest = template.replace(NAME_FIELD, "")
    if template.count(NAME_FIELD) != 1 or "{" in rest or "}" in rest:
        raise ConfigError(f"prompt template {template!r} must contain '{{name}}' exactly once and no other braces",
                          where=key, fix="write it like 'a photo of a {name}'")
    return template


def display_names(classes: tuple[str, ...], names: dict[str, str] | None = None,
                  vocabulary: Vocabulary = NUSCENES) -> dict[str, str]:
    """Class -> the words used for it in prompts (override, else humanised); override keys must
    be classes of ``vocabulary`` (the run's)."""
    names = dict(names or {})
    for cls in names:
        vocabulary.check(cls, where="detect2d.hf.prompt_names")
    return {cls: (names.get(cls) or humanize(cls)).strip() for cls in classes}


@dataclass(frozen=True)
class QuerySet:
    """One text query per (class, template): ``queries[i]`` asks for ``query_class[i]``."""

    queries: tuple[str, ...]
    query_class: tuple[str, ...]

    @classmethod
    def build(cls, classes: tuple[str, ...], templates: list[str], names: dict[str, str] | None = None,
              vocabulary: Vocabulary = NUSCENES) -> "QuerySet":
        if not classes:
            raise ConfigError("no classes to prompt for", where="classes", fix="list at least one class in the split")
        if not templates:
            raise ConfigError("no prompt templates", where="detect2d.hf.prompt_templates",
                              fix="give at least one template, e.g. ['a photo of a {name}']")
        words = display_names(classes, names, vocabulary)
        queries, owners = [], []
        for c in classes:
            for t in templates:
                queries.append(check_template(t, "detect2d.hf.prompt_templates").replace(NAME_FIELD, words[c]))
                owners.append(c)
        return cls(tuple(queries), tuple(owners))


@dataclass(frozen=True)
class Caption:
    """A Grounding DINO caption and, per class, the character span ``[start, end)`` of its name."""

    text: str
    classes: tuple[str, ...]
    spans: tuple[tuple[int, int], ...]

    @classmethod
    def build(cls, classes: tuple[str, ...], template: str, names: dict[str, str] | None = None,
              vocabulary: Vocabulary = NUSCENES) -> "Caption":
        """``"a car. a truck. ... a barrier."`` for template ``"a {name}"``. The caption is lower
        case (Grounding DINO's BERT tokenizer is uncased)."""
        if not classes:
            raise ConfigError("no classes to prompt for", where="classes", fix="list at least one class in the split")
        check_template(template, "detect2d.hf.caption_template")
        words = display_names(classes, names, vocabulary)
        prefix, suffix = template.lower().split(NAME_FIELD)
        text, spans = "", []
        for c in classes:
            name = words[c].lower()
            if "." in name:
                raise ConfigError(f"prompt name {name!r} contains '.', the Grounding DINO phrase separator",
                                  where="detect2d.hf.prompt_names", fix="remove the dot from the name")
            start = len(text) + len(prefix)
            spans.append((start, start + len(name)))
            text += f"{prefix}{name}{suffix}. "
        return cls(text.rstrip(), tuple(classes), tuple(spans))
