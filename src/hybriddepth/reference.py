"""The configuration's reference, generated from the code so that it cannot drift from it.

Every config key with its type, default and meaning (the comment on its dataclass field), the
packaged presets grouped by the command they configure (each preset's leading comment), and the
options of every registered net. The docs site's configuration and presets pages are these
functions' Markdown (``docs/hooks.py``); ``hybrid-depth presets`` prints the presets' summaries.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import json
import textwrap
import tokenize
import typing
from importlib import resources
from typing import Any

from hybriddepth.config import (
    STAGE_COMMANDS,
    BEVConfig,
    CoarseConfig,
    RunConfig,
    TowersConfig,
    VFIConfig,
    describe_type,
    list_presets,
    preset_stage,
)

# Each stage's command and config, in the order people meet them.
COMMANDS: dict[str, tuple[str, type]] = {
    kind.stage: (STAGE_COMMANDS[kind.stage].removeprefix("hybrid-depth "), kind)
    for kind in (RunConfig, CoarseConfig, VFIConfig, BEVConfig, TowersConfig)
}


def field_docs(cls: type) -> dict[str, str]:
    """The comment of each field of the dataclass ``cls``, from its source: the comment on the
    field's own lines, continued by the comment lines after it; a comment block standing before a
    field whose predecessor has no comment of its own belongs to that field."""
    source = textwrap.dedent(inspect.getsource(cls))
    comments: dict[int, str] = {}
    standalone: set[int] = set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            line = token.start[0]
            comments[line] = token.string.lstrip("#").strip()
            if not token.line[: token.start[1]].strip():
                standalone.add(line)
    (node,) = ast.parse(source).body
    statements = [s for s in node.body if isinstance(s, ast.AnnAssign)]
    docs: dict[str, str] = {}
    pending: list[str] = []  # a standalone block that waits for the next field
    previous: str | None = None
    # The fields end where the class's first other statement after them starts (a method).
    others = [s.lineno for s in node.body if not isinstance(s, ast.AnnAssign)]
    last_field = max((s.lineno for s in statements), default=0)
    fields_end = min((line for line in others if line > last_field), default=10**9)
    for statement in statements:
        name = statement.target.id
        start, end = statement.lineno, statement.end_lineno
        before = [
            line for line in sorted(standalone) if _last_end(statements, start) < line < start
        ]
        if before:
            block = [comments[line] for line in before]
            if previous is not None and docs.get(previous):
                docs[previous] = " ".join([docs[previous], *block])
            else:
                pending = block
        own = [comments[line] for line in range(start, end + 1) if line in comments]
        docs[name] = " ".join([*pending, *own])
        pending, previous = [], name
    tail = [line for line in sorted(standalone) if _last_end(statements, 10**9) < line < fields_end]
    if previous is not None and tail and docs.get(previous):
        docs[previous] = " ".join([docs[previous], *(comments[line] for line in tail)])
    return docs


def _last_end(statements: list[ast.AnnAssign], before: int) -> int:
    """The last line of the last field statement that starts before line ``before``."""
    ends = [s.end_lineno for s in statements if s.lineno < before]
    return max(ends, default=0)


def _value(value: Any) -> str:
    """A default as it is written in YAML."""
    if isinstance(value, float):
        return repr(value)
    return json.dumps(value)


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()


def _cell(text: str) -> str:
    """``text`` inside a Markdown table cell (no column breaks, no HTML tags)."""
    return text.replace("|", "\\|").replace("<", "&lt;")


def config_reference(stage: str) -> str:
    """The Markdown tables of every key of ``stage``'s config ("fine", "coarse", "vfi", "bev", "towers")."""
    command, cls = COMMANDS[stage]
    lines = [f"Keys of `hybrid-depth {command}` ({cls.__name__}):", ""]
    top: list[str] = []
    sections: list[str] = []
    instance = cls()
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            sections.append(_section(f.name, hint, getattr(instance, f.name), docs.get(f.name, "")))
        elif f.name != "stage":
            top.append(_row(f.name, hint, getattr(instance, f.name), docs.get(f.name, "")))
    lines += ["| key | type | default | meaning |", "| --- | --- | --- | --- |", *top]
    return "\n".join([*lines, *sections]) + "\n"


def _row(key: str, hint: Any, default: Any, doc: str) -> str:
    return (
        f"| `{key}` | `{_cell(describe_type(hint))}` | `{_cell(_value(default))}` | {_cell(doc)} |"
    )


def _section(name: str, cls: type, values: Any, comment: str) -> str:
    """One table for the sub-config ``name``, with the defaults this command gives it; headed by
    its class's docstring and the ``comment`` on the field that holds it."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    intro = " ".join(
        part for part in (inspect.cleandoc(cls.__doc__) if _own_doc(cls) else "", comment) if part
    )
    rows = [
        _row(f"{name}.{f.name}", hints[f.name], getattr(values, f.name), docs.get(f.name, ""))
        for f in dataclasses.fields(cls)
    ]
    text = ["", f"**`{name}`**" + (f": {' '.join(intro.split())}" if intro else ""), ""]
    return "\n".join(
        [*text, "| key | type | default | meaning |", "| --- | --- | --- | --- |", *rows]
    )


def _own_doc(cls: type) -> bool:
    """Whether ``cls`` has a docstring of its own (dataclasses write a signature otherwise)."""
    return bool(cls.__doc__) and not cls.__doc__.startswith(cls.__name__ + "(")


def preset_description(name: str) -> str:
    """A preset's leading comment block, as one paragraph."""
    text = (resources.files("hybriddepth.configs") / f"{name}.yaml").read_text(encoding="utf-8")
    lines = []
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    return " ".join(lines)


SUMMARY_WIDTH = 100  # characters of a preset's summary line


def preset_summary(name: str) -> str:
    """The first clause of a preset's description: up to its first colon, semicolon or full stop
    outside brackets, a short label before a colon ("Ablation: ...") joined with what follows;
    cut to ``SUMMARY_WIDTH``."""
    description = preset_description(name)
    depth, start = 0, 0
    summary = description.rstrip(".:")
    for i, char in enumerate(description):
        depth += {"(": 1, ")": -1}.get(char, 0)
        stop = description[i : i + 2]
        if depth == 0 and stop in (": ", ". ", "; "):
            if stop == ": " and i - start < 30 and start == 0:
                start = i + 2  # a label: keep going
                continue
            summary = description[:i]
            break
    if len(summary) > SUMMARY_WIDTH:
        summary = summary[: SUMMARY_WIDTH - 3].rsplit(" ", 1)[0].rstrip(" ,;(") + "..."
    return summary


def presets_by_command() -> dict[str, list[str]]:
    """The packaged presets grouped by the command they configure, in ``COMMANDS`` order."""
    grouped: dict[str, list[str]] = {command: [] for command, _ in COMMANDS.values()}
    for name in list_presets():
        grouped[COMMANDS[preset_stage(name)][0]].append(name)
    return grouped


def presets_reference() -> str:
    """The Markdown list of every packaged preset, grouped by command, with its description."""
    lines: list[str] = []
    for command, names in presets_by_command().items():
        lines += [f"## `hybrid-depth {command}`", "", "| preset | what it is |", "| --- | --- |"]
        lines += [f"| `{name}` | {_cell(preset_description(name))} |" for name in names]
        lines.append("")
    return "\n".join(lines)


def nets_reference() -> str:
    """The Markdown list of every registered net with its options and their defaults."""
    from hybriddepth.models import registry
    from hybriddepth.models.hybrid import HybridConfig

    hybrid = set(f.name for f in dataclasses.fields(HybridConfig))
    lines = [
        "Each net's options as its builder takes them, with the builder's defaults (a preset or "
        "`model.*_args` may give others: `model.depth_args` starts at `{pretrained: true}`).",
        "",
    ]
    for kind in ("depth", "pose", "vfi", "bev"):
        lines += [f"### {kind} nets (`model.{kind}_args`)", ""]
        for name, builder in registry.builders(kind).items():
            summary = " ".join(inspect.cleandoc(builder.__doc__ or "").split("\n\n")[0].split())
            signature = inspect.signature(builder).parameters
            own = [
                f"`{key}: {_cell(_value(p.default))}`"
                for key, p in signature.items()
                if p.kind is not p.VAR_KEYWORD and p.default is not p.empty
            ]
            options = registry.option_names(builder)
            extra = sorted(options - set(signature) - hybrid)
            parts = [", ".join(own)] if own else []
            if len(hybrid & options) > len(hybrid) // 2:
                parts.append("the Hybrid-depth options below")
            if extra:
                parts.append(", ".join(f"`{key}`" for key in extra))
            lines.append(
                f"- **`{name}`**: {_cell(summary)}"
                + (f" Options: {'; '.join(parts)}." if parts else "")
            )
        lines.append("")
    docs = field_docs(HybridConfig)
    hints = typing.get_type_hints(HybridConfig)
    lines += [
        "### Hybrid-depth options",
        "",
        "Every `hybrid_*` net and the Hybrid-depth encoders of the ManyDepth and Mono-ViFI nets take "
        "these in `model.depth_args`, `bevdet_hybrid` in `model.bev_args.depth_args`; the defaults "
        "are the paper's.",
        "",
        "| option | type | default | meaning |",
        "| --- | --- | --- | --- |",
    ]
    lines += [
        _row(f.name, hints[f.name], _default(f), docs.get(f.name, ""))
        for f in dataclasses.fields(HybridConfig)
    ]
    return "\n".join(lines) + "\n"
