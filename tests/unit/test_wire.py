"""common/wire.py: round trips, rejection of anything malformed, and no pickle ever."""

from __future__ import annotations

import pickle

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import wire
from common.batch import TransitionBatch

FUZZ = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def make_batch(n: int = 3, seed: int = 0) -> TransitionBatch:
    rng = np.random.default_rng(seed)
    return TransitionBatch(
        obs=rng.normal(size=(n, 2, 2)).astype(np.float32),
        action=rng.integers(0, 4, n).astype(np.int64),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=rng.normal(size=(n, 2, 2)).astype(np.float32),
        discount=np.array([0.0, 0.5, 0.25][:n] + [0.5] * max(0, n - 3), np.float32),
        priority=np.abs(rng.normal(size=n)).astype(np.float32),
        policy_version=np.arange(n, dtype=np.int64),
    )


def make_weights():
    rng = np.random.default_rng(1)
    return {"trunk.0.weight": rng.normal(size=(3, 2)).astype(np.float32), "trunk.0.bias": np.zeros(3, np.float32)}


def ext(dtype, shape, raw, code=1) -> msgpack.ExtType:
    return msgpack.ExtType(code, msgpack.packb([dtype, shape, raw], use_bin_type=True))


def envelope(body, kind="x", version=wire.VERSION, **extra) -> bytes:
    return msgpack.packb(
        {"format": wire.FORMAT, "kind": kind, "version": version, "body": body, **extra}, use_bin_type=True
    )


def assert_same(a, b):
    """Structural equality with arrays compared by dtype, shape and value."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b)
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


def sample_array(dtype: str, shape, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if dtype == "bool":
        return np.asarray(rng.random(shape) < 0.5)
    if dtype.startswith("float"):
        return np.asarray(rng.normal(size=shape), dtype=dtype)
    info = np.iinfo(dtype)
    return np.asarray(rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True))


# -- round trips --------------------------------------------------------------


@pytest.mark.parametrize("dtype", sorted(wire.DTYPES))
@pytest.mark.parametrize("shape", [(), (0,), (5,), (2, 3), (2, 0, 4), (1, 2, 3, 2)])
def test_array_round_trip_each_dtype(dtype, shape):
    a = sample_array(dtype, shape)
    out = wire.decode(wire.encode("x", a), "x")
    assert_same(a, out)
    assert out.flags.writeable and out.flags.owndata


def test_nested_body_round_trip():
    body = {
        "arrays": [sample_array(d, (3,), seed=i) for i, d in enumerate(sorted(wire.DTYPES))],
        "nested": {"a": {"b": [sample_array("float64", (2, 2)), None, True, 3, -2.5, "s", b"\x00\xff"]}},
        "none": None,
        "empty": {},
        "big": 2**63 - 1,
    }
    assert_same(body, wire.decode(wire.encode("thing", body), "thing"))


@pytest.mark.parametrize("nbytes", [0, 1, 255, 256, 65535, 65536, 70001])
@pytest.mark.parametrize("dtype", ["uint8", "bool", "float32"])
def test_array_encoding_is_msgpacks_own_at_every_bin_header_size(nbytes, dtype):
    """The array extension is packed by hand: it must be byte for byte what
    msgpack makes of [dtype, shape, raw], across the bin 8/16/32 boundaries."""
    itemsize = np.dtype(dtype).itemsize
    a = sample_array(dtype, (nbytes // itemsize,)) if nbytes % itemsize == 0 else sample_array(dtype, (nbytes,))
    reference = msgpack.packb(
        {
            "format": "qfleet",
            "kind": "x",
            "version": wire.VERSION,
            "body": msgpack.ExtType(1, msgpack.packb([dtype, list(a.shape), a.tobytes()], use_bin_type=True)),
        },
        use_bin_type=True,
    )
    assert wire.encode("x", a) == reference
    assert_same(a, wire.decode(reference, "x"))


@pytest.mark.parametrize(
    "a",
    [
        np.array(2.5, np.float32),
        np.ones((), bool),
        np.arange(6, dtype=">f4").reshape(2, 3),
        np.arange(12, dtype=np.int64).reshape(3, 4)[:, ::2],
        np.zeros((1,) * 20, np.uint8),
    ],
    ids=["0-d", "0-d bool", "big-endian", "strided", "20 dims"],
)
def test_array_encoding_is_msgpacks_own_for_odd_arrays(a):
    native = a.astype(a.dtype.newbyteorder("="))
    name = native.dtype.name
    reference = msgpack.packb(
        {
            "format": "qfleet",
            "kind": "x",
            "version": wire.VERSION,
            "body": msgpack.ExtType(
                1, msgpack.packb([name, list(a.shape), np.ascontiguousarray(native).tobytes()], use_bin_type=True)
            ),
        },
        use_bin_type=True,
    )
    assert wire.encode("x", a) == reference


def test_numpy_scalars_and_non_contiguous_arrays():
    base = np.arange(24, dtype=np.int64).reshape(4, 6)
    body = {
        "scalar": np.float32(1.5),
        "i": np.int64(7),
        "strided": base[:, ::2],
        "fortran": np.asfortranarray(base),
        "T": base.T,
    }
    out = wire.decode(wire.encode("x", body), "x")
    assert out["scalar"] == 1.5 and out["i"] == 7
    np.testing.assert_array_equal(out["strided"], base[:, ::2])
    np.testing.assert_array_equal(out["fortran"], base)
    np.testing.assert_array_equal(out["T"], base.T)


@pytest.mark.parametrize("dtype", [">f4", ">f8", ">i8", ">u4"])
def test_non_native_byte_order_arrays_keep_their_values(dtype):
    """A big-endian array has dtype.name 'float32' etc., but its raw bytes are big-endian.

    Encoding must either keep the values (convert to the native order) or refuse
    with WireError; silently reinterpreting the bytes corrupts the data.
    """
    a = np.array([1.0, 2.0, 3.0]).astype(dtype)
    try:
        data = wire.encode("x", a)
    except wire.WireError:
        return
    out = wire.decode(data, "x")
    np.testing.assert_array_equal(out, a.astype(a.dtype.newbyteorder("=")))


def test_batch_round_trip():
    batch = make_batch(5)
    out = wire.decode_batch(wire.encode_batch(batch))
    for name in ("obs", "action", "reward", "next_obs", "discount", "priority", "policy_version"):
        assert_same(getattr(batch, name), getattr(out, name))


def body_dtypes(payload: bytes) -> dict:
    return {name: col.dtype.name for name, col in wire.decode(payload, "batch").items()}


@pytest.mark.parametrize("top, wire_dtype", [(255, "uint8"), (256, "uint32"), (2**32 - 1, "uint32"), (2**32, "int64")])
def test_integer_columns_travel_narrow_and_arrive_as_int64(top, wire_dtype):
    batch = make_batch(4)
    batch = TransitionBatch(**{**batch.__dict__, "policy_version": np.array([0, 7, top - 1, top], np.int64)})
    payload = wire.encode_batch(batch)
    assert body_dtypes(payload)["policy_version"] == wire_dtype
    assert body_dtypes(payload)["action"] == "uint8"
    out = wire.decode_batch(payload)
    assert out.policy_version.dtype == np.int64 and out.action.dtype == np.int64
    np.testing.assert_array_equal(out.policy_version, batch.policy_version)
    np.testing.assert_array_equal(out.action, batch.action)
    # 7 of 8 bytes saved per action here, and per version where it fits a byte
    wide = wire.encode("batch", {name: getattr(batch, name) for name in wire.COLUMNS})
    assert len(payload) < len(wide)


def test_wide_int64_columns_still_decode():
    """A document with int64 columns (as written before narrowing) reads the same."""
    batch = make_batch(5)
    wide = wire.encode("batch", {name: getattr(batch, name) for name in wire.COLUMNS})
    assert body_dtypes(wide)["action"] == "int64"
    out = wire.decode_batch(wide)
    np.testing.assert_array_equal(out.action, batch.action)
    np.testing.assert_array_equal(out.policy_version, batch.policy_version)


def test_a_negative_action_is_not_narrowed_and_is_refused():
    batch = make_batch(3)
    bad = TransitionBatch(**{**batch.__dict__, "action": np.array([0, -1, 2], np.int64)})
    payload = wire.encode_batch(bad)
    assert body_dtypes(payload)["action"] == "int64"
    with pytest.raises(wire.WireError, match="action"):
        wire.decode_batch(payload)


def test_a_narrow_float_or_signed_column_is_refused():
    """Only the unsigned forms of the int64 columns are widened; others fail validation."""
    batch = make_batch(3)
    body = {name: getattr(batch, name) for name in wire.COLUMNS}
    for name, wrong in (("action", np.array([0, 1, 2], np.int32)), ("reward", np.array([1, 2, 3], np.uint8))):
        with pytest.raises(wire.WireError, match=name):
            wire.decode_batch(wire.encode("batch", {**body, name: wrong}))


def test_weights_round_trip():
    arrays = make_weights()
    version, out = wire.decode_weights(wire.encode_weights(42, arrays))
    assert version == 42
    assert_same(arrays, out)


def test_explicit_version_round_trip():
    data = wire.encode("x", [1, 2], version=7)
    assert wire.decode(data, "x", version=7) == [1, 2]


# -- rejection ----------------------------------------------------------------


def test_wrong_kind():
    with pytest.raises(wire.WireError):
        wire.decode(wire.encode_batch(make_batch()), "weights")
    with pytest.raises(wire.WireError):
        wire.decode_weights(wire.encode_batch(make_batch()))
    with pytest.raises(wire.WireError):
        wire.decode_batch(wire.encode_weights(1, make_weights()))


def test_wrong_version():
    with pytest.raises(wire.WireError):
        wire.decode(wire.encode("x", 1, version=wire.VERSION + 1), "x")
    with pytest.raises(wire.WireError):
        wire.decode(envelope(1, version="1"), "x")
    with pytest.raises(wire.WireError):
        wire.decode(envelope(1, version=None), "x")


@pytest.mark.parametrize(
    "doc",
    [
        {"kind": "x", "version": 1, "body": 1},  # no format marker
        {"format": "pickle", "kind": "x", "version": 1, "body": 1},
        {"format": None, "kind": "x", "version": 1, "body": 1},
        [wire.FORMAT, "x", 1, 1],  # not a map
        "qfleet",
        None,
    ],
)
def test_missing_or_wrong_format_marker(doc):
    with pytest.raises(wire.WireError):
        wire.decode(msgpack.packb(doc, use_bin_type=True), "x")


def test_unexpected_envelope_keys():
    with pytest.raises(wire.WireError):
        wire.decode(envelope(1, extra=2), "x")
    with pytest.raises(wire.WireError):
        wire.decode(msgpack.packb({"format": wire.FORMAT, "kind": "x", "version": 1}), "x")  # no body


def test_mixed_str_and_bytes_keys_raise_wire_error():
    """msgpack maps may have bytes keys beside str keys; decoding must still raise only WireError."""
    with pytest.raises(wire.WireError):
        wire.decode(msgpack.packb({"format": wire.FORMAT, "kind": "x", "version": 1, "body": 1, b"extra": 1}), "x")
    body = {name: ext(a.dtype.name, list(a.shape), a.tobytes()) for name, a in wire.batch_to_body(make_batch()).items()}
    body[b"extra"] = 1
    with pytest.raises(wire.WireError):
        wire.decode_batch(envelope(body, kind="batch"))


@pytest.mark.parametrize("cut", [0, 1, 10, "half", -1])
def test_truncated_bytes(cut):
    for data, dec in [
        (wire.encode_batch(make_batch()), wire.decode_batch),
        (wire.encode_weights(1, make_weights()), wire.decode_weights),
    ]:
        n = len(data) // 2 if cut == "half" else (len(data) - 1 if cut == -1 else cut)
        with pytest.raises(wire.WireError):
            dec(data[:n])


@pytest.mark.parametrize(
    "array_ext",
    [
        ext("float32", [3], b"\x00" * 8),  # 3 float32 need 12 bytes
        ext("float32", [3], b"\x00" * 16),
        ext("int64", [2, 2], b"\x00" * 24),
        ext("uint8", [], b""),  # a 0-d array needs 1 byte
        ext("float32", [-1], b""),  # negative dimension
        ext("float32", [True], b"\x00" * 4),  # bool is not a dimension
        ext("float32", ["3"], b"\x00" * 12),
        ext("float32", 3, b"\x00" * 12),  # shape not a list
        ext("float32", [3], "not bytes"),
        ext(3, [3], b"\x00" * 12),  # dtype not a string
        ext("object", [1], b"\x00" * 8),  # disallowed dtypes
        ext("complex64", [1], b"\x00" * 8),
        ext("float16", [2], b"\x00" * 4),
        ext("<f4", [1], b"\x00" * 4),  # a numpy spelling that is not in DTYPES
        ext("float32", [3], b"\x00" * 12, code=2),  # unknown extension code
        msgpack.ExtType(1, b"\xc1"),  # array header is not msgpack
        msgpack.ExtType(1, msgpack.packb(["float32", [1]])),  # header too short
        msgpack.ExtType(1, msgpack.packb({"dtype": "float32"})),
    ],
)
def test_malformed_arrays(array_ext):
    with pytest.raises(wire.WireError):
        wire.decode(envelope({"a": array_ext}), "x")


@pytest.mark.parametrize(
    "bad",
    [
        np.array([1 + 2j]),
        np.array([1 + 2j], dtype=np.complex64),
        np.array([object()], dtype=object),
        np.array([1.0], dtype=np.float16),
        np.array(["abc"]),
        np.array([1], dtype=np.int16),
    ],
)
def test_encode_refuses_disallowed_dtypes(bad):
    with pytest.raises(wire.WireError):
        wire.encode("x", {"a": bad})


@pytest.mark.parametrize("bad", [{1, 2}, object(), complex(1, 2), 2**64])
def test_encode_refuses_other_types(bad):
    with pytest.raises(wire.WireError):
        wire.encode("x", {"a": bad})


@pytest.mark.parametrize("data", [b"", b"\xc1", b"\xff\xff\xff", b"hello world", b"\x92\x01", "a str", None, 3])
def test_garbage(data):
    with pytest.raises(wire.WireError):
        wire.decode(data, "x")


def _batch_body_with(**changes):
    body = {**wire.batch_to_body(make_batch()), **changes}
    return wire.encode("batch", body)


@pytest.mark.parametrize(
    "data",
    [
        _batch_body_with(reward=np.zeros(3, np.float64)),  # wrong dtype
        _batch_body_with(reward=np.zeros(2, np.float32)),  # wrong length
        _batch_body_with(reward=np.array([0.0, np.nan, 0.0], np.float32)),
        _batch_body_with(priority=np.array([0.0, -1.0, 0.0], np.float32)),
        _batch_body_with(discount=np.array([0.0, 2.0, 0.0], np.float32)),
        _batch_body_with(action=np.array([0, -1, 0], np.int64)),
        _batch_body_with(next_obs=np.zeros((3, 4), np.float32)),
        _batch_body_with(action=[0, 1, 2]),  # a list, not an array
        _batch_body_with(extra=np.zeros(3, np.float32)),
        wire.encode("batch", {k: v for k, v in wire.batch_to_body(make_batch()).items() if k != "action"}),
        wire.encode("batch", [1, 2, 3]),
        wire.encode("batch", None),
    ],
)
def test_decode_batch_validates_fields(data):
    with pytest.raises(wire.WireError):
        wire.decode_batch(data)


@pytest.mark.parametrize(
    "body",
    [
        {"policy_version": 1, "arrays": {"w": np.zeros(2, np.float64)}},
        {"policy_version": 1, "arrays": {"w": np.array([np.nan], np.float32)}},
        {"policy_version": 1, "arrays": {"w": np.array([np.inf], np.float32)}},
        {"policy_version": 1, "arrays": {"w": [1.0, 2.0]}},
        {"policy_version": True, "arrays": {}},
        {"policy_version": "1", "arrays": {}},
        {"policy_version": 1.0, "arrays": {}},
        {"policy_version": 1, "arrays": [np.zeros(2, np.float32)]},
        {"arrays": {}},
        {"policy_version": 1},
        [1, {}],
    ],
)
def test_decode_weights_validates_fields(body):
    with pytest.raises(wire.WireError):
        wire.decode_weights(wire.encode("weights", body))


# -- never unpickle -------------------------------------------------------------

UNPICKLED: list[str] = []


def _record_unpickle():
    UNPICKLED.append("ran")
    return "pwned"


class Evil:
    def __reduce__(self):
        return (_record_unpickle, ())


def test_pickle_payloads_are_rejected_and_never_run():
    UNPICKLED.clear()
    payloads = [pickle.dumps(Evil(), protocol=p) for p in range(0, pickle.HIGHEST_PROTOCOL + 1)]
    payloads.append(pickle.dumps({"format": wire.FORMAT, "kind": "x", "version": 1, "body": Evil()}))
    # a pickle smuggled into an array with dtype object, or in an unknown extension type
    raw = pickle.dumps(Evil())
    payloads.append(envelope({"a": ext("object", [1], raw)}))
    payloads.append(envelope({"a": msgpack.ExtType(2, raw)}))
    payloads.append(envelope({"a": msgpack.ExtType(1, raw)}))
    for data in payloads:
        for dec in (lambda d: wire.decode(d, "x"), wire.decode_batch, wire.decode_weights):
            with pytest.raises(wire.WireError):
                dec(data)
    assert UNPICKLED == []
    # pickle bytes inside a valid document stay bytes: nothing is unpickled
    assert wire.decode(envelope(raw), "x") == raw
    assert UNPICKLED == []


def test_pickle_from_numpy_object_arrays_never_loads():
    """np.load(allow_pickle=True)-style payloads cannot reach numpy: dtype object is refused."""
    UNPICKLED.clear()
    obj = np.array([Evil()], dtype=object)
    with pytest.raises(wire.WireError):
        wire.encode("x", obj)
    with pytest.raises(wire.WireError):
        wire.decode(envelope(ext("object", [1], pickle.dumps(obj))), "x")
    assert UNPICKLED == []


# -- fuzzing ---------------------------------------------------------------------

DECODERS = [
    lambda d: wire.decode(d, "batch"),
    lambda d: wire.decode(d, "weights"),
    wire.decode_batch,
    wire.decode_weights,
]


def only_wire_errors(data: bytes):
    for dec in DECODERS:
        try:
            dec(data)
        except wire.WireError:
            pass


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_random_bytes(data):
    only_wire_errors(data)


@FUZZ
@given(st.binary(max_size=200))
def test_fuzz_random_bytes_behind_a_valid_prefix(tail):
    """Bytes that begin like a real envelope get further into the decoder."""
    prefix = wire.encode_batch(make_batch())[:40]
    only_wire_errors(prefix + tail)


VALID = [wire.encode_batch(make_batch(3)), wire.encode_weights(5, make_weights())]

mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(0, 7)),
    st.tuples(st.just("set"), st.integers(0, 10**6), st.integers(0, 255)),
    st.tuples(st.just("insert"), st.integers(0, 10**6), st.integers(0, 255)),
    st.tuples(st.just("delete"), st.integers(0, 10**6), st.just(0)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6), st.just(0)),
)


@FUZZ
@given(st.sampled_from(range(len(VALID))), st.lists(mutation, min_size=1, max_size=5))
def test_fuzz_mutations_of_valid_payloads(which, ops):
    data = bytearray(VALID[which])
    for op, pos, arg in ops:
        if not data:
            break
        i = pos % len(data)
        if op == "flip":
            data[i] ^= 1 << arg
        elif op == "set":
            data[i] = arg
        elif op == "insert":
            data.insert(i, arg)
        elif op == "delete":
            del data[i]
        else:
            data = data[:i]
    only_wire_errors(bytes(data))


json_like = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=5)
    | st.binary(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4) | st.binary(max_size=4), inner, max_size=4)
    ),
    max_leaves=12,
)


@FUZZ
@given(json_like, st.sampled_from(["batch", "weights", "x"]))
def test_fuzz_structured_documents(body, kind):
    """Well-formed msgpack envelopes with arbitrary bodies: typed decoders raise only WireError."""
    data = envelope(body, kind=kind)
    only_wire_errors(data)
