"""One compiled pass over a JSON body for the checks made before and after parsing it: its
deepest array/object nesting and its colons outside strings (which must match the keys parsed,
or the body has a duplicate key). The regular-expression form (`service.http_app`: strings
emptied by a regex into a copy, then a bracket table, a cumulative sum and a colon count over
it) took about 6x as long on a real 37 KB body. This loop gives the same two numbers and
leaves a body with a string left open to that form (None), so that malformed bodies are judged
exactly as before."""

from __future__ import annotations

import numpy as np

from risk_labels.jit import compiled

QUOTE, BACKSLASH = ord('"'), ord("\\")
OTHER, STRING, OPENS, CLOSES, COLON = 0, 1, 2, 3, 4
BYTE_CLASS = np.zeros(256, np.int8)  # byte -> what it does outside a string (one lookup per byte)
BYTE_CLASS[QUOTE] = STRING
BYTE_CLASS[list(b"[{")] = OPENS
BYTE_CLASS[list(b"]}")] = CLOSES
BYTE_CLASS[ord(":")] = COLON


@compiled
def _scan(body: np.ndarray, byte_class: np.ndarray) -> tuple[bool, int, int]:
    """(every string closed, deepest nesting, colons outside strings) of UTF-8 bytes."""
    depth = 0
    deepest = 0
    colons = 0
    i = 0
    n = body.size
    while i < n:
        kind = byte_class[body[i]]
        if kind == STRING:  # skip the string, escapes included, to its closing quote
            i += 1
            while i < n and body[i] != QUOTE:
                i += 2 if body[i] == BACKSLASH else 1
            if i >= n:
                return False, deepest, colons
        elif kind == OPENS:
            depth += 1
            if depth > deepest:
                deepest = depth
        elif kind == CLOSES:
            depth -= 1
        elif kind == COLON:
            colons += 1
        i += 1
    return True, deepest, colons


def json_shape(body: bytes) -> tuple[int, int] | None:
    """(deepest nesting, colons outside strings) of a JSON body, or None when a string is left
    open (the caller then uses the regular-expression form, which treats such a quote as text)."""
    closed, deepest, colons = _scan(np.frombuffer(body, np.uint8), BYTE_CLASS)
    return (int(deepest), int(colons)) if closed else None


def warm_up() -> None:
    """Compile (or load from the cache) the scan before the server turns ready."""
    json_shape(b'{"a": [1, "b\\"c"]}')
