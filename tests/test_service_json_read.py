"""POST /score bodies read straight from their bytes (service/json_read.py, service/json_numbers.py)
give the segments the parsed path gives (orjson, then the fast validator), bit for bit, and leave
every body they do not read with certainty to that path."""

from __future__ import annotations

import json
import random
import re
import struct
from decimal import Decimal

import numba
import numpy as np
import pytest
from test_service_fast import BAD, VALID, _assert_identical, _bad, fast_test_core

from service import json_numbers, json_read
from service.http_app import _decode, _load_json

LONG_INTEGER = re.compile(rb"-?\d{19,}")


@pytest.fixture(scope="module")
def core(tmp_path_factory):
    return fast_test_core(tmp_path_factory)


@numba.njit
def _convert(body, starts, values, ends):
    base = body.ctypes.data
    for k in range(starts.size):
        values[k], ends[k] = json_numbers.number(body, starts[k], base)


def _read_numbers(tokens: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each token converted where it lies in one comma-separated buffer: (values, ends, starts)."""
    body = b",".join(tokens) + b","
    starts = np.cumsum([0] + [len(t) + 1 for t in tokens[:-1]]).astype(np.int64)
    values, ends = np.empty(len(tokens)), np.empty(len(tokens), np.int64)
    _convert(np.frombuffer(body, np.uint8), starts, values, ends)
    return values, ends, starts


def _python_value(token: bytes) -> float:
    """What orjson / Python give: an integer token becomes an int, then a float (so -0 is 0.0)."""
    return float(int(token)) if re.fullmatch(rb"-?\d+", token) else float(token)


def _tokens(seed: int, count: int) -> list[bytes]:
    rng = random.Random(seed)
    out = []
    while len(out) < count:  # reprs of doubles drawn from all bit patterns
        d = struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0]
        if np.isfinite(d):
            out.append(repr(d).encode())
    for _ in range(count):  # digit strings of every length with exponents across the whole range
        digits = "".join(rng.choice("0123456789") for _ in range(rng.randint(1, 20)))
        sign = "-" if rng.random() < 0.3 else ""
        out.append(f"{sign}{digits[0]}.{digits[1:] or '0'}e{rng.randint(-350, 320)}".encode())
    for _ in range(count):  # what real segments carry: coordinates and 3-decimal values
        out.append(repr(rng.uniform(-2000, 2000)).encode())
        out.append(f"{rng.uniform(-50, 50):.3f}".encode())
        out.append(str(rng.randint(-10**6, 10**6)).encode())
    for _ in range(count // 4):  # exact midpoints between neighbouring doubles: ties to even
        m, e = rng.getrandbits(53) | 1 << 52, rng.randint(-60, 60)
        mid = Decimal(2 * m + 1) * Decimal(2) ** (e - 1)
        out.append((format(mid, "f") if abs(e) < 30 else format(mid, "e")).encode())
    return out


EDGE_TOKENS = [
    b"0", b"-0", b"0.0", b"-0.0", b"0e0", b"-0E+0", b"0.000", b"1", b"-1", b"1E5", b"1e-5", b"1.5e+3",
    b"0.1", b"0.2", b"0.30000000000000004", b"9007199254740992", b"9007199254740993",
    b"9007199254740993.0", b"9007199254740993e0", b"123456789012345678", b"1e22", b"1e23",
    b"1.7976931348623157e308", b"1.7976931348623158e308", b"1e309", b"2.2250738585072014e-308",
    b"2.2250738585072011e-308", b"4.9e-324", b"2.4703282292062328e-324", b"1e-400", b"-1e-400",
    b"1.00000000000000011102230246251565404236316680908203125", b"7.3177701707893310e+15",
]


@pytest.mark.parametrize("seed", [1, 2])
def test_numbers_equal_python_bit_for_bit(seed):
    tokens = [t for t in _tokens(seed, 6000) + EDGE_TOKENS if not LONG_INTEGER.fullmatch(t)]
    values, ends, starts = _read_numbers(tokens)
    want = np.array([_python_value(t) for t in tokens])
    assert (ends == starts + np.array([len(t) for t in tokens])).all()
    wrong = [(t, v, w) for t, v, w in zip(tokens, values, want, strict=True)
             if np.float64(v).view(np.int64) != np.float64(w).view(np.int64)]
    assert wrong == []


def test_eisel_lemire_takes_the_long_decimals_and_rounds_them_correctly():
    rng = random.Random(3)
    checked = 0
    for _ in range(4000):
        w, q = rng.randint(1, 10**18 - 1), rng.randint(-330, 300)
        got = json_numbers.eisel_lemire(w, q)
        if got >= 0.0:
            want = float(f"{w}e{q}")
            assert np.float64(got).view(np.int64) == np.float64(want).view(np.int64), (w, q)
            checked += 1
    assert checked > 3400  # all but subnormal and overflowing results (strtod's)
    assert json_numbers.eisel_lemire(1, -330) == -1.0 and json_numbers.eisel_lemire(1, 309) == -1.0


@pytest.mark.parametrize("token", [b"01", b"1.", b".5", b"+1", b"-", b"1e", b"1e+", b"--1", b"NaN",
                                   b"Infinity", b"-Infinity", b"0x10", b"1234567890123456789"])
def test_tokens_that_are_not_json_numbers_or_too_long_are_refused(token):
    _, ends, starts = _read_numbers([token])
    assert ends[0] == -1 or ends[0] != starts[0] + len(token)  # refused, or stops before the end


def _bodies():
    """Every valid segment of the fast tests, dumped in several layouts."""
    out = []
    for i, d in enumerate(VALID):
        out.append(json.dumps(d).encode())
        if i % 3 == 0:
            out.append(json.dumps(d, indent=2).encode())
            out.append(json.dumps(d, separators=(",", ":")).encode())
            shuffled = dict(reversed(list(d.items())))
            shuffled["agents"] = [dict(reversed(list(a.items()))) for a in d["agents"]]
            out.append(json.dumps(shuffled).encode())
    out.append(json.dumps(VALID[:3]).encode())  # a list of segments
    out.append(b" \t\r\n" + json.dumps([VALID[4]]).encode() + b"\n")
    return out


BODIES = _bodies()


@pytest.mark.parametrize("i", range(len(BODIES)))
def test_bodies_read_from_bytes_equal_the_parsed_path(core, i):
    body = BODIES[i]
    fast = core.prepare_body(body)
    assert fast is not None, "a plain body must be read straight from its bytes"
    payload = _load_json(body)
    slow = core.prepare_request(payload)
    assert fast[0] == isinstance(payload, list) and len(fast[1]) == len(slow)
    for (a, n), (b, m) in zip(fast[1], slow, strict=True):
        assert n == m
        _assert_identical(a, b)


def test_decode_answers_from_the_bytes_when_it_can(core, monkeypatch):
    calls = []
    monkeypatch.setattr("service.http_app._load_json", lambda body: calls.append(body) or _load_json(body))
    listed, prepared = _decode(core, BODIES[0])
    assert calls == [] and listed is False and len(prepared) == 1
    escaped = BODIES[0].replace(b'"agent-0"', b'"agent\\u002d0"')  # the same id, escaped
    listed, prepared = _decode(core, escaped)
    assert calls == [escaped] and prepared[0][0].agent_ids[0] == "agent-0"


NOT_PLAIN = {
    "escape": lambda b: b.replace(b'"agent-0"', b'"agent\\n0"'),
    "non_ascii": lambda b: b.replace(b'"agent-0"', '"agént-0"'.encode()),
    "null_map_id": lambda b: b[:-1] + b', "map_id": null}',
    "unknown_key": lambda b: b[:-1] + b', "colour": "red"}',
    "repeated_key": lambda b: b[:-1] + b', "dt": 0.1}',
    "repeated_agent_key": lambda b: b.replace(b'"type": "car"', b'"type": "car", "type": "car"', 1),
    "trailing_garbage": lambda b: b + b" x",
    "two_values": lambda b: b + b" {}",
    "trailing_comma": lambda b: b.replace(b"]", b", ]", 1),
    "missing_comma": lambda b: b.replace(b", ", b" ", 1),
    "leading_zero": lambda b: b.replace(b'"dt": 0.1', b'"dt": 00.1'),
    "true_in_x": lambda b: re.sub(rb'"x": \[[-\d.e]+', b'"x": [true', b, count=1),
    "empty_array": lambda b: re.sub(rb'"vx": \[[^\]]*\]', b'"vx": []', b, count=1),
    "empty_object_map": lambda b: json.dumps(dict(json.loads(b), map={})).encode(),
    "single_quotes": lambda b: b.replace(b'"dt"', b"'dt'"),
    "bom": lambda b: b"\xef\xbb\xbf" + b,
    "nested_list": lambda b: b"[[" + b + b"]]",
    "empty_list": lambda b: b"[]",
    "string_not_closed": lambda b: b[:b.index(b'"agent-0"') + 3],
}


@pytest.mark.parametrize("case", sorted(NOT_PLAIN))
def test_bodies_not_in_plain_form_are_left_to_the_parser(core, case):
    body = NOT_PLAIN[case](json.dumps(VALID[0]).encode())
    assert body != json.dumps(VALID[0]).encode()
    assert core.prepare_body(body) is None


@pytest.mark.parametrize("case", sorted(BAD))
def test_invalid_segments_are_left_to_the_parser_which_names_the_field(core, case):
    body = json.dumps(_bad(BAD[case][0])).encode()
    assert core.prepare_body(body) is None  # NaN / inf / bool / str are not read; the rest fail the checks


def test_too_many_segments_or_agents_are_left_to_the_parser(core):
    assert core.prepare_body(json.dumps(VALID[:1] * 5).encode()) is None  # max_segments_per_request 4
    many = json.loads(json.dumps(VALID[0]))
    many["agents"] = [dict(many["agents"][0], id=f"a{k}") for k in range(core.limits.max_agents + 1)]
    assert core.prepare_body(json.dumps(many).encode()) is None


def test_every_cut_and_random_edit_is_refused_or_read_as_the_parser_reads_it(core):
    """A prefix of a body is never accepted; a body with one byte changed, inserted or removed is
    either refused or, where the parser accepts it too, gives the parser's segments bit for bit."""
    body = json.dumps(VALID[0]).encode()
    assert all(core.prepare_body(body[:k]) is None for k in range(len(body)))
    rng = random.Random(7)
    alphabet = b'0123456789-+.eE,:[]{}" \ntruefalsnl\\'
    accepted = 0
    for _ in range(1500):
        k = rng.randrange(len(body))
        edit = rng.choice(("replace", "insert", "delete"))
        byte = bytes([rng.choice(alphabet)])
        changed = {"replace": body[:k] + byte + body[k + 1:], "insert": body[:k] + byte + body[k:],
                   "delete": body[:k] + body[k + 1:]}[edit]
        fast = core.prepare_body(changed)
        if fast is None:
            continue
        accepted += 1
        payload = _load_json(changed)  # the parser must accept it too, and read the same
        slow = core.prepare_request(payload)
        assert fast[0] == isinstance(payload, list)
        for (a, _), (b, _) in zip(fast[1], slow, strict=True):
            _assert_identical(a, b)
    assert accepted > 100  # digits changed inside numbers, whitespace added: still read


def test_warm_up_turns_the_reader_off_where_the_c_library_reads_numbers_differently(monkeypatch):
    json_read.warm_up()
    assert json_read.ENABLED
    monkeypatch.setattr(json_read.orjson, "loads", lambda text: [v + 1.0 for v in json.loads(text)])
    try:
        json_read.warm_up()
        assert not json_read.ENABLED
        assert json_read.read_body(BODIES[0], 4, 16, 0.1) is None
    finally:
        monkeypatch.undo()
        json_read.warm_up()
    assert json_read.ENABLED
