"""POST /score bodies read straight from their JSON bytes into numpy, without Python objects.

Why: turning a body into arrays through a parser took about half a millisecond of the event loop
per median segment (orjson builds a dict and a Python float per number, then the validator walks
those lists into numpy; 0.47 ms for the bench's 37 KB segment), a fifth of the HTTP event loop's
CPU per segment. One compiled pass checks the body against the segment schema's form and
writes every number into one float64 array and every structure into index tables; what is left
in Python is a few slices per segment.

Only the plain form that JSON writers produce is read here: the schema's keys, each at most once
per object; strings of printable ASCII without escapes; numbers as JSON spells them (integers of
at most 18 digits); whitespace anywhere JSON allows it. Anything else, valid or not (escapes,
non-ASCII text, null, unknown or repeated keys, bad JSON, ...), returns None, and the caller
parses the body as before (service.http_app: orjson, then the fast validator or the reference
path), so that accepted input, answers and error messages are the same either way.

Numbers equal orjson's bit for bit: service.json_numbers converts them (an integer token as an
integer, decimals correctly rounded; tests compare them with Python's float on random and edge
tokens). Its last resort is the C library's `strtod`, which reads the locale's decimal point,
so `warm_up` checks the reader against orjson and turns it off (`ENABLED`) where they differ.
"""

from __future__ import annotations

import numpy as np
import orjson

from risk_labels.jit import compiled, inlined
from service.json_numbers import number
from service.wire_read import WireSegment, texts

ENABLED = True  # False when warm_up found the C library reading numbers differently from orjson

QUOTE, BACKSLASH = ord('"'), ord("\\")
COMMA, COLON = ord(","), ord(":")
OPEN_OBJECT, CLOSE_OBJECT, OPEN_ARRAY, CLOSE_ARRAY = (ord(c) for c in "{}[]")
TRUE, FALSE = np.frombuffer(b"true", np.uint8), np.frombuffer(b"false", np.uint8)

# the schema's keys; each object's key is looked up among its own group (first, count)
KEY_NAMES = ("id", "dt", "agents", "map", "map_id",  # segment
             "id", "type", "length", "width", "x", "y", "vx", "vy", "heading", "valid",  # agent
             "type", "points",  # polyline
             "polylines")  # map
SEGMENT_KEYS, AGENT_KEYS, POLYLINE_KEYS, MAP_KEYS = (0, 5), (5, 10), (15, 2), (17, 1)
KEYS = np.zeros((len(KEY_NAMES), max(map(len, KEY_NAMES))), np.uint8)
KEY_LENGTHS = np.array([len(k) for k in KEY_NAMES], np.int64)
for _row, _name in enumerate(KEY_NAMES):
    KEYS[_row, :len(_name)] = np.frombuffer(_name.encode(), np.uint8)

# tables: one row per segment / agent / polyline; -1 where a field was absent
S_ID, S_DT, S_AGENT0, S_AGENTS, S_POLY0, S_POLYS, S_MAP_ID = 0, 2, 3, 4, 5, 6, 7
SEG_COLUMNS = 9  # id (start, length), dt (index into the numbers), agents (first, count),
# polylines (first, count), map_id (start, length): string spans as wire_read's, for its texts()
A_ID, A_TYPE, A_LENGTH, A_WIDTH, A_ARRAYS, A_VALID = 0, 2, 4, 5, 6, 16
AGENT_COLUMNS = 18  # id, type (start, length); length, width (index); x, y, vx, vy, heading
# (first index, count) each; valid (first index into the flags, count)
P_TYPE, P_POINTS = 0, 2
POLY_COLUMNS = 4  # type (start, length), points (first index, number of points)
C_NUMBERS, C_FLAGS, C_SEGMENTS, C_AGENTS, C_POLYS = range(5)  # used rows of each output


@compiled
def _ws(b, i):
    while i < b.size and (b[i] == 32 or b[i] == 10 or b[i] == 13 or b[i] == 9):
        i += 1
    return i


@compiled
def _string(b, i):
    """(start, end, next) of the string at b[i], printable ASCII without escapes; -1s otherwise."""
    if i >= b.size or b[i] != QUOTE:
        return -1, -1, -1
    j = i + 1
    while j < b.size:
        c = b[j]
        if c == QUOTE:
            return i + 1, j, j + 1
        if c < 32 or c > 126 or c == BACKSLASH:
            return -1, -1, -1
        j += 1
    return -1, -1, -1


@compiled
def _key(b, i, names, lengths, first, count):
    """(index within the group, next after the colon) of the object key at b[i]; -1s when it is
    not one of the group's."""
    s, e, i = _string(b, i)
    if s < 0:
        return -1, -1
    found = -1
    for k in range(first, first + count):
        if lengths[k] == e - s:
            same = True
            for j in range(e - s):
                if b[s + j] != names[k, j]:
                    same = False
                    break
            if same:
                found = k - first
                break
    if found < 0:
        return -1, -1
    i = _ws(b, i)
    if i >= b.size or b[i] != COLON:
        return -1, -1
    return found, _ws(b, i + 1)


@compiled
def _after_item(b, i, close):
    """(next item's position or the position after `close`, 1 if an item follows / 0 if closed);
    -1s on anything else."""
    i = _ws(b, i)
    if i < b.size and b[i] == COMMA:
        return _ws(b, i + 1), 1
    if i < b.size and b[i] == close:
        return i + 1, 0
    return -1, -1


@inlined
def _open(b, i, bracket):
    """Position of the first item after the `bracket` at b[i] (and whitespace), or -1."""
    if i >= b.size or b[i] != bracket:
        return -1
    return _ws(b, i + 1)


@inlined
def _member(b, i, names, lengths, group, seen):
    """(key index within `group`, position of its value, keys seen so far) of the next member of
    an object; key -1 for an unknown key or one seen before (bits of `seen`)."""
    k, i = _key(b, i, names, lengths, group[0], group[1])
    if k < 0 or seen & (1 << k):
        return -1, -1, seen
    return k, i, seen | (1 << k)


@inlined
def _text_span(b, i, table, row, column):
    """The string at b[i] as (start, length) into table[row, column:column + 2]: next, or -1."""
    s, e, i = _string(b, i)
    table[row, column] = s
    table[row, column + 1] = e - s
    return i


@compiled
def _one_number(b, i, base, nums, used):
    """One number at b[i] appended to nums: (its index, next), next -1 when there is none."""
    if used[C_NUMBERS] >= nums.size:
        return -1, -1
    value, i = number(b, i, base)
    nums[used[C_NUMBERS]] = value
    used[C_NUMBERS] += 1
    return used[C_NUMBERS] - 1, i


@inlined
def _literal(b, i, word):
    """Position after `word` (uint8 array) when b[i:] starts with it, else -1."""
    if i + word.size > b.size:
        return -1
    for j in range(word.size):
        if b[i + j] != word[j]:
            return -1
    return i + word.size


@compiled
def _numbers(b, i, base, nums, used):
    """A non-empty array of numbers at b[i] appended to nums: (first index, count, next)."""
    i = _open(b, i, OPEN_ARRAY)
    if i < 0:
        return -1, 0, -1
    first = used[C_NUMBERS]
    more = 1
    while more == 1:
        if used[C_NUMBERS] >= nums.size:
            return -1, 0, -1
        value, i = number(b, i, base)
        if i < 0:
            return -1, 0, -1
        nums[used[C_NUMBERS]] = value
        used[C_NUMBERS] += 1
        i, more = _after_item(b, i, CLOSE_ARRAY)
        if i < 0:
            return -1, 0, -1
    return first, used[C_NUMBERS] - first, i


@compiled
def _flags(b, i, flags, used):
    """A non-empty array of true / false at b[i] appended to flags: (first index, count, next)."""
    i = _open(b, i, OPEN_ARRAY)
    if i < 0:
        return -1, 0, -1
    first = used[C_FLAGS]
    more = 1
    while more == 1:
        if used[C_FLAGS] >= flags.size:
            return -1, 0, -1
        after = _literal(b, i, TRUE)
        flags[used[C_FLAGS]] = after >= 0
        i = after if after >= 0 else _literal(b, i, FALSE)
        if i < 0:
            return -1, 0, -1
        used[C_FLAGS] += 1
        i, more = _after_item(b, i, CLOSE_ARRAY)
        if i < 0:
            return -1, 0, -1
    return first, used[C_FLAGS] - first, i


@compiled
def _points(b, i, base, nums, used):
    """A non-empty array of [x, y] pairs at b[i] appended to nums: (first index, pairs, next)."""
    i = _open(b, i, OPEN_ARRAY)
    if i < 0:
        return -1, 0, -1
    first = used[C_NUMBERS]
    more = 1
    while more == 1:
        start, count, i = _numbers(b, i, base, nums, used)
        if start < 0 or count != 2:
            return -1, 0, -1
        i, more = _after_item(b, i, CLOSE_ARRAY)
        if i < 0:
            return -1, 0, -1
    return first, (used[C_NUMBERS] - first) // 2, i


@compiled
def _agent(b, i, base, nums, flags, agents, used, names, lengths):
    """One agent object at b[i] into its row of `agents`: next position, or -1."""
    row = used[C_AGENTS]
    i = _open(b, i, OPEN_OBJECT)
    if row >= agents.shape[0] or i < 0:
        return -1
    used[C_AGENTS] += 1
    agents[row, :] = -1
    seen = 0
    more = 1
    while more == 1:
        k, i, seen = _member(b, i, names, lengths, AGENT_KEYS, seen)
        if k < 0:
            return -1
        if k <= 1:  # id, type
            i = _text_span(b, i, agents, row, 2 * k)
        elif k <= 3:  # length, width
            agents[row, A_LENGTH + k - 2], i = _one_number(b, i, base, nums, used)
        elif k <= 8:  # x, y, vx, vy, heading
            first, count, i = _numbers(b, i, base, nums, used)
            agents[row, A_ARRAYS + 2 * (k - 4)] = first
            agents[row, A_ARRAYS + 2 * (k - 4) + 1] = count
        else:  # valid
            first, count, i = _flags(b, i, flags, used)
            agents[row, A_VALID] = first
            agents[row, A_VALID + 1] = count
        if i < 0:
            return -1
        i, more = _after_item(b, i, CLOSE_OBJECT)
        if i < 0:
            return -1
    return i if seen & 0x1FF == 0x1FF else -1  # every key but valid is required


@compiled
def _polyline(b, i, base, nums, polys, used, names, lengths):
    """One {"type", "points"} object at b[i] into its row of `polys`: next position, or -1."""
    row = used[C_POLYS]
    i = _open(b, i, OPEN_OBJECT)
    if row >= polys.shape[0] or i < 0:
        return -1
    used[C_POLYS] += 1
    seen = 0
    more = 1
    while more == 1:
        k, i, seen = _member(b, i, names, lengths, POLYLINE_KEYS, seen)
        if k < 0:
            return -1
        if k == 0:
            i = _text_span(b, i, polys, row, P_TYPE)
        else:
            first, count, i = _points(b, i, base, nums, used)
            polys[row, P_POINTS] = first
            polys[row, P_POINTS + 1] = count
        if i < 0:
            return -1
        i, more = _after_item(b, i, CLOSE_OBJECT)
        if i < 0:
            return -1
    return i if seen == 3 else -1


@compiled
def _map(b, i, base, nums, polys, used, names, lengths):
    """{"polylines": [...]} at b[i] (an empty list allowed): next position, or -1."""
    i = _open(b, i, OPEN_OBJECT)
    if i < 0:
        return -1
    k, i = _key(b, i, names, lengths, MAP_KEYS[0], MAP_KEYS[1])
    i = _open(b, i, OPEN_ARRAY) if k == 0 else -1
    if i < 0:
        return -1
    if i < b.size and b[i] == CLOSE_ARRAY:
        i += 1
    else:
        more = 1
        while more == 1:
            i = _polyline(b, i, base, nums, polys, used, names, lengths)
            if i < 0:
                return -1
            i, more = _after_item(b, i, CLOSE_ARRAY)
            if i < 0:
                return -1
    i = _ws(b, i)
    return i + 1 if i < b.size and b[i] == CLOSE_OBJECT else -1


@compiled
def _segment(b, i, base, nums, flags, segs, agents, polys, used, names, lengths):
    """One segment object at b[i] into its row of `segs`: next position, or -1."""
    row = used[C_SEGMENTS]
    i = _open(b, i, OPEN_OBJECT)
    if row >= segs.shape[0] or i < 0:
        return -1
    used[C_SEGMENTS] += 1
    segs[row, :] = -1
    segs[row, S_AGENT0] = used[C_AGENTS]
    segs[row, S_POLY0] = used[C_POLYS]
    seen = 0
    more = 1
    while more == 1:
        k, i, seen = _member(b, i, names, lengths, SEGMENT_KEYS, seen)
        if k < 0:
            return -1
        if k == 0 or k == 4:  # id, map_id
            i = _text_span(b, i, segs, row, S_ID if k == 0 else S_MAP_ID)
        elif k == 1:  # dt
            segs[row, S_DT], i = _one_number(b, i, base, nums, used)
        elif k == 2:  # agents
            i = _open(b, i, OPEN_ARRAY)
            going = 1 if i >= 0 else 0
            while going == 1:
                i = _agent(b, i, base, nums, flags, agents, used, names, lengths)
                if i < 0:
                    return -1
                i, going = _after_item(b, i, CLOSE_ARRAY)
                if i < 0:
                    return -1
        else:  # map
            i = _map(b, i, base, nums, polys, used, names, lengths)
        if i < 0:
            return -1
        i, more = _after_item(b, i, CLOSE_OBJECT)
        if i < 0:
            return -1
    segs[row, S_AGENTS] = used[C_AGENTS] - segs[row, S_AGENT0]
    segs[row, S_POLYS] = used[C_POLYS] - segs[row, S_POLY0]
    if seen & 0b101 != 0b101 or seen & 0b11000 == 0b11000:  # id and agents required; map or map_id
        return -1
    return i


@compiled
def _read(b, nums, flags, segs, agents, polys, used, names, lengths):
    """The whole body: 1 for a list of segments, 0 for one segment, -1 when not in plain form."""
    base = b.ctypes.data
    i = _ws(b, 0)
    listed = 1 if i < b.size and b[i] == OPEN_ARRAY else 0
    if listed:
        i = _open(b, i, OPEN_ARRAY)
    more = 1
    while more == 1:
        i = _segment(b, i, base, nums, flags, segs, agents, polys, used, names, lengths)
        if i < 0:
            return -1
        if not listed:
            break
        i, more = _after_item(b, i, CLOSE_ARRAY)
        if i < 0:
            return -1
    return listed if _ws(b, i) == b.size else -1


def read_body(body: bytes, max_segments: int, max_agents: int,
              default_dt: float) -> tuple[bool, list[WireSegment]] | None:
    """(whether the body is a list, its segments as WireSegment fields) or None (see the module
    docstring); at most max_segments segments of at most max_agents agents each."""
    if not ENABLED:
        return None
    b = np.frombuffer(body, np.uint8)
    rows = b.size // 16 + 1  # an agent, polyline or segment object takes more bytes than that
    nums = np.empty(b.size // 2 + 1)  # a number and its separator take two bytes at least
    flags = np.empty(b.size // 5 + 1, dtype=bool)
    segs = np.empty((min(rows, max_segments + 1), SEG_COLUMNS), np.int64)
    agents = np.empty((rows, AGENT_COLUMNS), np.int64)
    polys = np.empty((rows, POLY_COLUMNS), np.int64)
    used = np.zeros(5, np.int64)
    listed = _read(b, nums, flags, segs, agents, polys, used, KEYS, KEY_LENGTHS)
    n_segments = int(used[C_SEGMENTS])
    if listed < 0 or n_segments > max_segments:
        return None
    out = []
    for row in segs[:n_segments]:
        seg = _assemble(body, row, nums, flags, agents, polys, max_agents, default_dt)
        if seg is None:
            return None
        out.append(seg)
    return bool(listed), out


def _assemble(body: bytes, row: np.ndarray, nums: np.ndarray, flags: np.ndarray, agents: np.ndarray,
              polys: np.ndarray, max_agents: int, default_dt: float) -> WireSegment | None:
    """One segment's row of the tables -> its fields, or None where the arrays' lengths differ."""
    a0, n = int(row[S_AGENT0]), int(row[S_AGENTS])
    if not 1 <= n <= max_agents:
        return None
    rows = agents[a0:a0 + n]
    counts = rows[:, A_ARRAYS + 1:A_ARRAYS + 10:2]
    t = int(counts[0, 0])
    if (counts != t).any():
        return None
    starts = rows[:, A_ARRAYS:A_ARRAYS + 10:2]
    out = WireSegment()
    out.stacked = nums[starts[:, :, None] + np.arange(t)].transpose(1, 0, 2)  # (5, N, T)
    has_valid = rows[:, A_VALID] >= 0
    out.valid = None
    if has_valid.any():
        if (rows[has_valid, A_VALID + 1] != t).any():
            return None
        out.valid = np.ones((n, t), dtype=bool)
        out.valid[has_valid] = flags[rows[has_valid, A_VALID, None] + np.arange(t)]
    out.id, out.map_id = texts(body, row[None], S_ID)[0], None
    if row[S_MAP_ID] >= 0:
        out.map_id = texts(body, row[None], S_MAP_ID)[0]
    out.dt = float(nums[row[S_DT]]) if row[S_DT] >= 0 else default_dt
    out.agent_ids, out.agent_types = texts(body, rows, A_ID), texts(body, rows, A_TYPE)
    out.length, out.width = nums[rows[:, A_LENGTH]], nums[rows[:, A_WIDTH]]
    p = polys[row[S_POLY0]:row[S_POLY0] + row[S_POLYS]]
    out.poly_types = texts(body, p, P_TYPE)
    out.counts = p[:, P_POINTS + 1].tolist()
    if len(p):  # a map's points lie one after the other in nums
        first = int(p[0, P_POINTS])
        out.points = nums[first:first + 2 * sum(out.counts)].reshape(-1, 2)
    else:
        out.points = np.zeros((0, 2))
    return out


def warm_up() -> None:
    """Compile (or load from the disk cache) the reader now, and check it against orjson on
    numbers of every kind it converts (the fast path, strtod's, integers, signed zeros): where
    the two differ (a C locale with another decimal point), the reader is turned off."""
    global ENABLED
    values = [0.1, -2.5, 1e22, 123.456, 0.1 + 0.2, 1010.2345678901234, -0.0, 5e-324, 1.7976931348623157e308]
    text = "[" + ", ".join([*map(repr, values), "-0", "12", "1E5", "-7e-3"]) + "]"
    body = ('{"id": "s", "agents": [{"id": "a", "type": "car", "length": 4, "width": 2.0, "x": '
            + text + ', "y": ' + text + ', "vx": ' + text + ', "vy": ' + text + ', "heading": ' + text
            + ', "valid": [true, false' + ", true" * 11 + ']}], "map": {"polylines": []}}').encode()
    ENABLED = True
    got = read_body(body, 1, 1, 0.1)
    want = np.array(orjson.loads(text), dtype=np.float64)
    same = got is not None and got[1][0].stacked.shape == (5, 1, want.size) and all(
        np.array_equal(got[1][0].stacked[k, 0].view(np.int64), want.view(np.int64)) for k in range(5))
    if not same:
        ENABLED = False
