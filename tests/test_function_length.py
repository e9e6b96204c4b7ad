"""No function in production code is longer than 60 lines unless its docstring says why (issue 12).

A function's length is end_lineno - lineno + 1 (the def line to its last line; decorators not counted).
A longer one passes only if its docstring contains "Long because" followed by a reason."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 60
# A reason is at least a few words after the phrase, not just the phrase itself.
REASON = re.compile(r"Long because\s+\S+(\s+\S+){2,}")


def _files() -> list[Path]:
    files = [p for top in ("shared", "operator", "channel", "slave") for p in (ROOT / top).rglob("*.py")]
    assert len(files) > 40
    return sorted(files)


def _offenders(source: str, name: str) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        length = node.end_lineno - node.lineno + 1
        if length <= MAX_LINES:
            continue
        doc = ast.get_docstring(node) or ""
        if not REASON.search(" ".join(doc.split())):
            out.append(f"{name}:{node.lineno} {node.name} is {length} lines")
    return out


def test_no_long_function_without_a_reason():
    found = [o for p in _files() for o in _offenders(p.read_text(), str(p.relative_to(ROOT)))]
    assert not found, "\n".join(found)


def _planted(doc: str, body_lines: int = MAX_LINES) -> str:
    body = "".join(f"    x{i} = {i}\n" for i in range(body_lines))
    return f'def f():\n    """{doc}"""\n{body}'


def test_the_walk_catches_a_planted_long_function():
    assert _offenders(_planted("Does things."), "planted")
    assert _offenders(_planted("Long because"), "planted")  # the phrase alone is no reason
    assert not _offenders(_planted("Long because calls cost time in the hot loop."), "planted")
    assert not _offenders(_planted("Short.", body_lines=MAX_LINES - 2), "planted")  # def + doc + 58 = 60
    method = "class C:\n" + "".join("    " + line + "\n" for line in _planted("No reason.").splitlines())
    assert _offenders(method, "planted")
