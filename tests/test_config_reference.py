"""``labelfactory config`` is the reference every config error points to: each key it prints, unset
ones included, comes with its one-line description (issue 13, section 6)."""

from __future__ import annotations

import re

import pytest
from pydantic import create_model

from labelfactory.config import Section
from labelfactory.config_reference import config_reference
from labelfactory.data.adapters import adapter_kinds
from tests.distributed.pipeline import invoke

_NOT_SET = re.compile(r"^# ([^ ]+) = \(not set\)$")
#: top-level sections whose keys are not checked yet.
UNCHECKED: tuple[str, ...] = ()


def _key(line: str) -> str | None:
    """The key a reference line sets or shows unset, else None (a comment, a header, a blank)."""
    unset = _NOT_SET.match(line)
    if unset:
        return unset.group(1)
    return line.split(" = ", 1)[0] if line and not line.startswith(("#", "[")) else None


def undocumented(text: str, unchecked: tuple[str, ...] = ()) -> list[str]:
    """``section.key`` of every key of a reference without a description line right above it, and
    ``section.sub`` of every sub-table without its ``# section.sub: ...`` line."""
    missing, section, previous = [], "", ""
    lines = text.splitlines()
    for line in lines:
        if line.startswith("["):
            section = line.strip("[]")
            if "." in section and section.split(".")[0] not in unchecked and \
                    not any(ln.startswith(f"# {section}: ") for ln in lines):
                missing.append(section)
        key = _key(line)
        described = previous.startswith("# ") and _key(previous) is None
        if key is not None and not described and section.split(".")[0] not in unchecked:
            missing.append(f"{section}.{key}")
        previous = line
    return missing


class _Toy(Section):
    #: documented.
    a: int = 1
    b: int = 2
    c: str | None = None


class _ToyOuter(Section):
    #: documented.
    x: int = 0
    inner: _Toy = _Toy()


def test_a_key_without_a_description_is_found():
    toy = create_model("ToyConfig", toy=(_ToyOuter, _ToyOuter()))()
    text = config_reference(toy)
    assert "# c = (not set)" in text
    assert undocumented(text) == ["toy.inner", "toy.inner.b", "toy.inner.c"]
    assert undocumented(text, unchecked=("toy",)) == []


KINDS = sorted(adapter_kinds())
VOCABULARY = ('classes.vocabulary={name="mine", classes=["car", "cone"], '
              'size_priors={car=[4.0, 2.0, 1.5], cone=[0.4, 0.4, 0.7]}, headingless=["cone"]}')


@pytest.mark.parametrize("overrides", [[], *([f'dataset.kind="{k}"'] for k in KINDS), [VOCABULARY, 'classes.seen=["car"]']],
                         ids=["defaults", *KINDS, "own-vocabulary"])
def test_every_printed_key_has_a_description(overrides):
    result = invoke("config", *(a for o in overrides for a in ("--set", o)))
    assert result.exit_code == 0, result.output
    assert "[dataset]" in result.output and "[classes]" in result.output, result.output
    assert undocumented(result.output, UNCHECKED) == []


def test_keys_without_a_value_are_printed_with_their_description():
    text = invoke("config").output
    for dotted in ("classes.seen", "classes.unseen", "teacher.model.match_max_center_distance"):
        section, key = dotted.rsplit(".", 1)
        lines = text.splitlines()
        start = lines.index(f"[{section}]")
        at = next(i for i in range(start + 1, len(lines)) if lines[i] == f"# {key} = (not set)")
        assert lines[at - 1].startswith("# ") and _key(lines[at - 1]) is None, dotted
