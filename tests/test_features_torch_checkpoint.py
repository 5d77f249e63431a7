"""Tests of raumvo_jax.features.torch_checkpoint against checkpoints written here by hand.

No torch anywhere: the files are built with ``pickle`` and ``zipfile`` in the two layouts
``torch.save`` writes (zip since torch 1.6, legacy before), with stand-ins for ``torch.FloatStorage``
and ``torch._utils._rebuild_tensor_v2`` that pickle under torch's names. The expected arrays are
made by plain numpy indexing of the storage, independently of the reader's ``as_strided``.
"""

import collections
import io
import os
import pickle
import struct
import sys
import types
import zipfile

import ml_dtypes
import numpy as np
import pytest

from raumvo_jax.features.torch_checkpoint import load_torch_checkpoint

_TYPES = {np.dtype("float32"): "FloatStorage", np.dtype("float64"): "DoubleStorage", np.dtype("float16"): "HalfStorage",
          np.dtype("int64"): "LongStorage", np.dtype("int32"): "IntStorage", np.dtype("uint8"): "ByteStorage",
          np.dtype("int8"): "CharStorage", np.dtype("bool"): "BoolStorage",
          np.dtype(ml_dtypes.bfloat16): "BFloat16Storage"}


class _Storage:
    def __init__(self, key: str, data: np.ndarray):
        self.key, self.data = key, np.ascontiguousarray(data).ravel()


class _Tensor:
    def __init__(self, storage: _Storage, offset, size, stride, parameter=False):
        self.storage, self.offset, self.size, self.stride, self.parameter = storage, offset, size, stride, parameter

    def __reduce__(self):
        torch_utils = sys.modules["torch._utils"]
        tensor = (torch_utils._rebuild_tensor_v2, (self.storage, self.offset, tuple(self.size), tuple(self.stride),
                                                   False, collections.OrderedDict()))
        if not self.parameter:
            return tensor
        return (torch_utils._rebuild_parameter, (_Reduced(tensor), False, collections.OrderedDict()))


class _Reduced:
    def __init__(self, reduced):
        self.reduced = reduced

    def __reduce__(self):
        return self.reduced


@pytest.fixture
def fake_torch(monkeypatch):
    """Modules named ``torch`` and ``torch._utils`` whose objects pickle under torch's global names."""
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")
    for name in set(_TYPES.values()):
        setattr(torch, name, type(name, (), {"__module__": "torch"}))
    for name in ("_rebuild_tensor_v2", "_rebuild_parameter"):
        def fn(*args):  # never called: only pickled by name
            raise AssertionError
        fn.__module__, fn.__name__, fn.__qualname__ = "torch._utils", name, name
        setattr(utils, name, fn)
    torch._utils = utils
    monkeypatch.setitem(sys.modules, "torch", torch)
    monkeypatch.setitem(sys.modules, "torch._utils", utils)
    return torch


class _Pickler(pickle.Pickler):
    def __init__(self, file, legacy: bool, seen: list):
        super().__init__(file, protocol=2)
        self.legacy, self.seen = legacy, seen

    def persistent_id(self, obj):
        if not isinstance(obj, _Storage):
            return None
        if obj not in self.seen:
            self.seen.append(obj)
        kind = getattr(sys.modules["torch"], _TYPES[obj.data.dtype])
        pid = ("storage", kind, obj.key, "cuda:0", obj.data.size)
        return pid + (None,) if self.legacy else pid


def _write_zip(path, obj, byteorder="little", prefix="archive", drop_record=None):
    buf, seen = io.BytesIO(), []
    _Pickler(buf, False, seen).dump(obj)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr(f"{prefix}/data.pkl", buf.getvalue())
        z.writestr(f"{prefix}/byteorder", byteorder)
        for s in seen:
            if s.key != drop_record:
                data = s.data if byteorder == "little" else s.data.astype(s.data.dtype.newbyteorder(">"))
                z.writestr(f"{prefix}/data/{s.key}", data.tobytes())
        z.writestr(f"{prefix}/version", "3\n")


def _write_legacy(path, obj, truncate=0):
    buf, seen = io.BytesIO(), []
    for head in (0x1950A86A20F9469CFC6C, 1001, {"protocol_version": 1001, "little_endian": True,
                                                 "type_sizes": {"short": 2, "int": 4, "long": 4}}):
        pickle.dump(head, buf, protocol=2)
    _Pickler(buf, True, seen).dump(obj)
    pickle.dump([s.key for s in seen], buf, protocol=2)
    for s in seen:
        buf.write(struct.pack("<q", s.data.size))
        buf.write(s.data.tobytes())
    data = buf.getvalue()
    with open(path, "wb") as f:
        f.write(data[:len(data) - truncate])


def _example():
    """A checkpoint with every layout the reader must honour, and the arrays it must return."""
    base = np.arange(24, dtype=np.float32).reshape(4, 6) * 0.5 - 3.0
    shared = _Storage("0", base)
    flat = base.ravel()
    rng = np.random.default_rng(0)
    half = rng.normal(size=(2, 3)).astype(np.float16)
    longs = np.array([-(2 ** 40), 7, 3], np.int64)
    flags = np.array([True, False, True, True])
    bf = np.array([1.5, -2.25, 1e-3], ml_dtypes.bfloat16)
    obj = {
        "extractor": collections.OrderedDict([
            ("conv.weight", _Tensor(shared, 0, (4, 6), (6, 1))),
            ("conv.weight_t", _Tensor(shared, 0, (6, 4), (1, 6))),  # a transposed view
            ("strided", _Tensor(shared, 6, (3,), (2,))),  # offset and step into the same storage
            ("scalar", _Tensor(shared, 5, (), ())),
            ("empty", _Tensor(shared, 0, (0, 3), (3, 1))),
            ("param", _Tensor(_Storage("1", half), 0, (2, 3), (3, 1), parameter=True)),
            ("longs", _Tensor(_Storage("2", longs), 0, (3,), (1,))),
            ("flags", _Tensor(_Storage("3", flags), 1, (3,), (1,))),
            ("bf16", _Tensor(_Storage("4", bf), 0, (3,), (1,))),
        ]),
        "epoch": 12,
        "name": "disk",
        "sizes": [1, (2, 3)],
    }
    expected = {
        "conv.weight": base, "conv.weight_t": base.T, "strided": flat[6:12:2], "scalar": np.float32(flat[5]),
        "empty": np.zeros((0, 3), np.float32), "param": half, "longs": longs, "flags": flags[1:], "bf16": bf,
    }
    return obj, expected


def _check(loaded, expected):
    assert set(loaded) == {"extractor", "epoch", "name", "sizes"}
    assert type(loaded["extractor"]) is dict  # OrderedDict -> dict
    assert list(loaded["extractor"]) == list(expected)  # order kept
    assert loaded["epoch"] == 12 and loaded["name"] == "disk" and loaded["sizes"] == [1, (2, 3)]
    for key, want in expected.items():
        got = loaded["extractor"][key]
        assert isinstance(got, np.ndarray), key
        assert got.dtype == np.asarray(want).dtype and got.shape == np.shape(want), key
        assert got.flags.c_contiguous, key
        np.testing.assert_array_equal(got, want, err_msg=key)


def test_zip_format(tmp_path, fake_torch):
    obj, expected = _example()
    _write_zip(tmp_path / "a.pth", obj)
    _check(load_torch_checkpoint(tmp_path / "a.pth"), expected)


def test_zip_format_big_endian(tmp_path, fake_torch):
    obj, expected = _example()
    _write_zip(tmp_path / "b.pth", obj, byteorder="big", prefix="other_name")
    loaded = load_torch_checkpoint(tmp_path / "b.pth")
    _check(loaded, expected)
    assert loaded["extractor"]["longs"].dtype.byteorder in "=|<"  # native order handed out


def test_legacy_format(tmp_path, fake_torch):
    obj, expected = _example()
    _write_legacy(tmp_path / "c.pth", obj)
    _check(load_torch_checkpoint(tmp_path / "c.pth"), expected)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


@pytest.mark.parametrize("layout", ["zip", "legacy"])
def test_refuses_other_globals_without_running_them(tmp_path, fake_torch, layout):
    marker = tmp_path / "pwned"
    obj = {"weight": _Evil(marker)}
    path = tmp_path / "evil.pth"
    (_write_zip if layout == "zip" else _write_legacy)(path, obj)
    with pytest.raises(ValueError, match=r"evil\.pth: refusing the pickled global (posix|nt|os)\.mkdir") as info:
        load_torch_checkpoint(path)
    assert "\n" not in str(info.value)
    assert not marker.exists()


def test_refuses_broken_files(tmp_path, fake_torch):
    obj, _ = _example()
    _write_zip(tmp_path / "missing.pth", obj, drop_record="2")
    with pytest.raises(ValueError, match=r"missing\.pth: the storage record archive/data/2 is missing"):
        load_torch_checkpoint(tmp_path / "missing.pth")
    _write_legacy(tmp_path / "short.pth", obj, truncate=3)
    with pytest.raises(ValueError, match=r"short\.pth: legacy file ends inside storage 4"):
        load_torch_checkpoint(tmp_path / "short.pth")
    past = {"w": _Tensor(_Storage("0", np.zeros(6, np.float32)), 2, (2, 3), (3, 1))}
    _write_zip(tmp_path / "past.pth", past)
    with pytest.raises(ValueError, match=r"past\.pth: a tensor of size \(2, 3\).*reaches past its storage of 6"):
        load_torch_checkpoint(tmp_path / "past.pth")
    _write_zip(tmp_path / "list.pth", [_Tensor(_Storage("0", np.zeros(6, np.float32)), 0, (2, 3), (3, 1))])
    with pytest.raises(ValueError, match=r"list\.pth: the checkpoint holds a list, not a mapping"):
        load_torch_checkpoint(tmp_path / "list.pth")
    (tmp_path / "noise.pth").write_bytes(np.random.default_rng(1).bytes(300))
    with pytest.raises(ValueError, match=r"noise\.pth: neither a zip archive nor a legacy torch.save file"):
        load_torch_checkpoint(tmp_path / "noise.pth")
    with pytest.raises(FileNotFoundError, match=r"absent\.pth: checkpoint file not found"):
        load_torch_checkpoint(tmp_path / "absent.pth")
