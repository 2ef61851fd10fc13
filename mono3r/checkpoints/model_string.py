"""Parse DUSt3R model strings (``AsymmetricCroCo3DStereo(k=v, ...)``) without ``eval``.

Only a call with keyword arguments whose values are literals is accepted: strings, numbers,
booleans, (nested) tuples, the bare name ``inf`` and unary minus. Anything else is refused.
"""

from __future__ import annotations

import ast
import math

from .validate import MODEL_STRING_MAX_CHARS, MODEL_STRING_MAX_NESTING, excerpt

MODEL_CLASS = "AsymmetricCroCo3DStereo"


class ModelStringError(ValueError):
    pass


def _literal(node: ast.AST, text: str, key: str):
    if isinstance(node, ast.Constant) and isinstance(node.value, (str, int, float, bool)):
        return node.value
    if isinstance(node, ast.Tuple):
        return tuple(_literal(e, text, key) for e in node.elts)
    if isinstance(node, ast.List):
        return [_literal(e, text, key) for e in node.elts]
    if isinstance(node, ast.Name) and node.id == "inf":
        return math.inf
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        value = _literal(node.operand, text, key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ModelStringError(f"cannot negate {excerpt(value)} in model string {excerpt(text)}")
        return -value
    raise ModelStringError(
        f"model string {excerpt(text)}: key {excerpt(key)}: only literal values are allowed, "
        f"found {excerpt(ast.dump(node))}"
    )


def parse_model_string(text: str) -> tuple[str, dict]:
    """Return ``(class_name, kwargs)``. Leading/trailing whitespace is ignored.

    The text is bounded before it is parsed (:data:`MODEL_STRING_MAX_CHARS` characters,
    :data:`MODEL_STRING_MAX_NESTING` levels of brackets), so a hostile string can neither
    exhaust memory nor Python's recursion limit."""
    if not isinstance(text, str):
        raise ModelStringError(f"the model string is a {type(text).__name__}, expected text")
    if len(text) > MODEL_STRING_MAX_CHARS:
        raise ModelStringError(
            f"model string of {len(text)} characters, expected at most {MODEL_STRING_MAX_CHARS}: {excerpt(text)}"
        )
    depth = deepest = 0
    for ch in text:
        if ch in "([{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in ")]}":
            depth -= 1
    if deepest > MODEL_STRING_MAX_NESTING:
        raise ModelStringError(
            f"model string nests brackets {deepest} deep, expected at most {MODEL_STRING_MAX_NESTING}: {excerpt(text)}"
        )
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except (SyntaxError, ValueError) as e:
        msg = getattr(e, "msg", str(e))
        raise ModelStringError(f"model string {excerpt(text)} is not a Python call expression: {msg}") from None
    call = tree.body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name):
        raise ModelStringError(f"model string {excerpt(text)}: expected NAME(key=value, ...)")
    if call.args or any(k.arg is None for k in call.keywords):
        raise ModelStringError(f"model string {excerpt(text)}: only keyword arguments are allowed")
    if call.func.id != MODEL_CLASS:
        raise ModelStringError(
            f"model string {excerpt(text)}: unknown model class {excerpt(call.func.id)}, expected {MODEL_CLASS}"
        )
    return call.func.id, {k.arg: _literal(k.value, text, k.arg) for k in call.keywords}


def upstream_rewrite(text: str) -> str:
    """The text transformation DUSt3R's ``load_model`` applies before ``eval`` (documented
    behaviour, reproduced for comparison; our loader parses the original string instead)."""
    text = text.replace("ManyAR_PatchEmbed", "PatchEmbedDust3R")
    if "landscape_only" not in text:
        text = text[:-1] + ", landscape_only=False)"
    else:
        text = text.replace(" ", "").replace("landscape_only=True", "landscape_only=False")
    if "landscape_only=False" not in text:
        raise ModelStringError(f"rewritten model string lacks landscape_only=False: {text!r}")
    return text
