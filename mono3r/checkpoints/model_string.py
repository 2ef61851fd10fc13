"""Parse DUSt3R model strings (``AsymmetricCroCo3DStereo(k=v, ...)``) without ``eval``.

Only a call with keyword arguments whose values are literals is accepted: strings, numbers,
booleans, (nested) tuples, the bare name ``inf`` and unary minus. Anything else is refused.
"""

from __future__ import annotations

import ast
import math

MODEL_CLASS = "AsymmetricCroCo3DStereo"


class ModelStringError(ValueError):
    pass


def _literal(node: ast.AST, text: str):
    if isinstance(node, ast.Constant) and isinstance(node.value, (str, int, float, bool)):
        return node.value
    if isinstance(node, ast.Tuple):
        return tuple(_literal(e, text) for e in node.elts)
    if isinstance(node, ast.List):
        return [_literal(e, text) for e in node.elts]
    if isinstance(node, ast.Name) and node.id == "inf":
        return math.inf
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        value = _literal(node.operand, text)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ModelStringError(f"cannot negate {value!r} in model string {text!r}")
        return -value
    raise ModelStringError(
        f"model string {text!r}: only literal keyword values are allowed, found {ast.dump(node)[:80]}"
    )


def parse_model_string(text: str) -> tuple[str, dict]:
    """Return ``(class_name, kwargs)``. Leading/trailing whitespace is ignored."""
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as e:
        raise ModelStringError(f"model string {text!r} is not a Python call expression: {e.msg}") from None
    call = tree.body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name):
        raise ModelStringError(f"model string {text!r}: expected NAME(key=value, ...)")
    if call.args or any(k.arg is None for k in call.keywords):
        raise ModelStringError(f"model string {text!r}: only keyword arguments are allowed")
    if call.func.id != MODEL_CLASS:
        raise ModelStringError(f"model string {text!r}: unknown model class {call.func.id!r}, expected {MODEL_CLASS}")
    return call.func.id, {k.arg: _literal(k.value, text) for k in call.keywords}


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
