"""Every encode-like function of the library has at most 80 lines of code (issue 21).

The functions are found in the code by their names (:data:`ENCODE_LIKE`), not listed by
hand: in every module of ``btfcompress/``, each ``def`` (module level, method or nested)
whose name, leading underscores removed, starts with ``encode`` or ``compress``, or
starts with ``_run``, or ends with ``_pass`` / ``_passes`` (the passes of
``codec.encode``). A line of code is a line that holds a Python token: blank lines,
comment lines and the docstring's lines do not count; the signature and decorators do.

``python tests/test_function_length.py`` prints every such function with its count.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

LIMIT = 80
ROOT = Path(__file__).resolve().parents[1] / "btfcompress"
#: The naming rule of an encode-like function.
ENCODE_LIKE = re.compile(r"^_*(encode|compress)|^_run|_pass(es)?$")

_NOT_CODE = {
    tokenize.COMMENT,
    tokenize.NL,
    tokenize.NEWLINE,
    tokenize.INDENT,
    tokenize.DEDENT,
    tokenize.ENCODING,
    tokenize.ENDMARKER,
}


def token_lines(text: str) -> set[int]:
    """The line numbers that hold a token other than a comment or a line break."""
    lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type not in _NOT_CODE:
            lines.update(range(tok.start[0], tok.end[0] + 1))
    return lines


def _docstring_lines(node: ast.AST) -> set[int]:
    body = getattr(node, "body", [])
    first = body[0] if body else None
    if (
        isinstance(first, ast.Expr)
        and isinstance(first.value, ast.Constant)
        and isinstance(first.value.value, str)
    ):
        return set(range(first.lineno, first.end_lineno + 1))
    return set()


def code_length(node: ast.FunctionDef | ast.AsyncFunctionDef, code: set[int]) -> int:
    """Lines of code of one function (decorators and signature in, docstring out)."""
    start = min([node.lineno, *(d.lineno for d in node.decorator_list)])
    span = set(range(start, node.end_lineno + 1))
    return len((span & code) - _docstring_lines(node))


def lengths(text: str) -> dict[str, int]:
    """``{qualified name: lines of code}`` of the encode-like functions in ``text``."""
    code = token_lines(text)
    out: dict[str, int] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef) and ENCODE_LIKE.search(child.name):
                    out[name] = code_length(child, code)
                visit(child, f"{name}.")
            else:
                visit(child, prefix)

    visit(ast.parse(text), "")
    return out


def encode_like() -> dict[str, int]:
    """``{"module/path.py::qualified.name": lines of code}`` over the whole library."""
    out: dict[str, int] = {}
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).as_posix()
        for name, n in lengths(path.read_text(encoding="utf-8")).items():
            out[f"{rel}::{name}"] = n
    return out


FOUND = encode_like()


def test_the_counter_counts_code_lines_only():
    text = '''
def encode_x(a,
             b):
    """Doc
    string."""
    # a comment

    y = (a +
         b)
    return y  # trailing comment


def helper():
    return 1
'''
    assert lengths(text) == {"encode_x": 5}  # signature 2, the sum 2, the return 1


def test_the_counter_finds_methods_nested_functions_and_decorators():
    text = """
class C:
    @staticmethod
    def _encode_tile(x):
        def _run_one():
            return x
        return _run_one()

def decode(x):
    return x

def _code_pass():
    pass
"""
    assert lengths(text) == {"C._encode_tile": 5, "C._encode_tile._run_one": 2, "_code_pass": 2}


def test_the_rule_finds_every_front_door_and_pass():
    """The rule is not vacuous: the encoders the issue names are among what it finds."""
    names = {key.split("::")[1] for key in FOUND}
    for name in (
        "encode",
        "encode_multiview",
        "encode_auto",
        "encode_for_scene",
        "encode_numpy",
        "compress",
        "_run_multi",
        "_code_pass",
        "_write_pass",
    ):
        assert name in names, name


@pytest.mark.parametrize("function", sorted(FOUND))
def test_encode_like_function_is_short(function):
    assert FOUND[function] <= LIMIT, (
        f"{function}: {FOUND[function]} lines of code (docstring, comments and blank lines "
        f"excluded); at most {LIMIT}: split it into well-named steps"
    )


if __name__ == "__main__":
    for key, n in sorted(FOUND.items(), key=lambda kv: (-kv[1], kv[0])):
        print(f"{n:4d} {'OVER' if n > LIMIT else '    '} {key}")
