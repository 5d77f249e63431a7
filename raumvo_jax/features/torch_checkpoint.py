"""PyTorch checkpoints (``.pth`` / ``.pt``) read into numpy without torch.

``load_torch_checkpoint(path) -> dict``: the object ``torch.save`` wrote (a state dict, or a dict
of state dicts), with every tensor a numpy array of its dtype, shape, strides and storage offset
(copied to a C-contiguous array), and every ``OrderedDict`` a plain ``dict``.

Two on-disk formats are read (both are what ``torch.load`` reads):

- the zip format (torch >= 1.6): ``PREFIX/data.pkl`` is a pickle whose persistent ids
  ``("storage", StorageType, key, location, numel)`` name the records ``PREFIX/data/<key>`` that
  hold the raw storage bytes (``PREFIX/byteorder`` says ``little`` or ``big``; absent = little);
- the legacy format (torch < 1.6): five concatenated items: three small pickles (the magic
  number 0x1950a86a20f9469cfc6c, protocol version 1001, system info), the object's pickle whose
  persistent ids are ``("storage", StorageType, key, location, numel, view)``, a pickle of the list
  of storage keys, then for each key in that order an int64 element count followed by the raw
  bytes of that storage.

The unpickler is restricted: the only globals it resolves are the tensor rebuild functions of
``torch._utils`` (``_rebuild_tensor``, ``_rebuild_tensor_v2``, ``_rebuild_parameter``), the storage
types (``torch.FloatStorage`` ...) and ``collections.OrderedDict``; any other global (the way a
malicious pickle runs code) is refused, naming it. Storage locations (``cuda:0``) are ignored:
everything lands on the host. Problems are one-line ``ValueError``s naming the file.
"""

from __future__ import annotations

import collections
import io
import os
import pathlib
import pickle
import struct
import zipfile

import numpy as np

__all__ = ["load_torch_checkpoint", "STORAGE_DTYPES"]

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001


def _bfloat16():
    import ml_dtypes  # a dependency of jax

    return np.dtype(ml_dtypes.bfloat16)


# torch storage type name -> numpy dtype (little endian)
STORAGE_DTYPES: dict[str, object] = {
    "DoubleStorage": np.dtype("<f8"), "FloatStorage": np.dtype("<f4"), "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": "bfloat16", "LongStorage": np.dtype("<i8"), "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"), "CharStorage": np.dtype("i1"), "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"), "ComplexFloatStorage": np.dtype("<c8"), "ComplexDoubleStorage": np.dtype("<c16"),
}


class _StorageType:
    """Stands for ``torch.<name>Storage`` inside the pickle: it only carries the dtype."""

    def __init__(self, name: str):
        self.name = name
        dtype = STORAGE_DTYPES[name]
        self.dtype = _bfloat16() if isinstance(dtype, str) else dtype


class _Storage:
    """A flat typed storage: a 1-d numpy array (filled later in the legacy format)."""

    def __init__(self, dtype: np.dtype, numel: int):
        self.dtype, self.numel = dtype, int(numel)
        self.array: np.ndarray | None = None


class _StorageView:
    """A legacy view into a root storage: elements ``[offset, offset + size)``."""

    def __init__(self, root: _Storage, offset: int, size: int):
        self.root, self.offset, self.size = root, int(offset), int(size)

    @property
    def dtype(self):
        return self.root.dtype

    @property
    def array(self):
        return None if self.root.array is None else self.root.array[self.offset:self.offset + self.size]


class _LazyTensor:
    """A tensor whose storage bytes are read after the pickle (legacy format)."""

    def __init__(self, storage, offset: int, size, stride):
        self.storage, self.offset = storage, int(offset)
        self.size = tuple(int(s) for s in size)
        self.stride = tuple(int(s) for s in stride)


class CheckpointError(ValueError):
    """A file that is not a readable PyTorch checkpoint (raised with the file's name)."""


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored):
    # _rebuild_tensor(storage, offset, size, stride) and
    # _rebuild_tensor_v2(storage, offset, size, stride, requires_grad, backward_hooks[, metadata])
    if not isinstance(storage, (_Storage, _StorageView)):
        raise CheckpointError(f"a tensor is rebuilt from {type(storage).__name__}, not from a storage")
    if len(size) != len(stride):
        raise CheckpointError(f"a tensor has size {tuple(size)} but stride {tuple(stride)}")
    return _LazyTensor(storage, storage_offset, size, stride)


def _rebuild_parameter(data, *_ignored):
    # _rebuild_parameter(data, requires_grad, backward_hooks): a Parameter is its tensor
    if not isinstance(data, _LazyTensor):
        raise CheckpointError(f"a parameter wraps {type(data).__name__}, not a tensor")
    return data


_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
}


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, storages: dict, load_record=None):
        super().__init__(file, encoding="utf-8")
        self._storages = storages  # key -> _Storage (shared between calls: the legacy key list)
        self._load_record = load_record  # zip: key, dtype, numel -> 1-d array

    def find_class(self, module, name):
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module == "torch" and name in STORAGE_DTYPES:
            return _StorageType(name)
        raise CheckpointError(f"refusing the pickled global {module}.{name} (only torch tensors, storages "
                              "and OrderedDict are read)")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise CheckpointError(f"unknown persistent id {str(pid)[:80]}")
        storage_type, key, numel = pid[1], str(pid[2]), pid[4]
        if not isinstance(storage_type, _StorageType):
            raise CheckpointError(f"persistent id names {storage_type!r}, not a torch storage type")
        if key not in self._storages:
            storage = _Storage(storage_type.dtype, numel)
            if self._load_record is not None:
                storage.array = self._load_record(key, storage.dtype, storage.numel)
            self._storages[key] = storage
        storage = self._storages[key]
        view = pid[5] if len(pid) > 5 else None
        if view is not None:  # legacy (view_key, offset, view_size)
            _view_key, offset, view_size = view
            return _StorageView(storage, offset, view_size)
        return storage


def _materialise(obj):
    """Replace lazy tensors by numpy arrays and OrderedDicts by dicts, recursively."""
    if isinstance(obj, _LazyTensor):
        flat = obj.storage.array
        if flat is None:
            raise CheckpointError("a tensor's storage is missing from the file")
        if any(s < 0 for s in obj.size) or any(s < 0 for s in obj.stride):
            raise CheckpointError(f"a tensor has negative size {obj.size} or stride {obj.stride}")
        native = flat.dtype.newbyteorder("=")
        if 0 in obj.size:
            return np.zeros(obj.size, native)
        last = obj.offset + sum((n - 1) * s for n, s in zip(obj.size, obj.stride))
        if obj.offset < 0 or last >= flat.shape[0]:
            raise CheckpointError(f"a tensor of size {obj.size}, stride {obj.stride} and offset {obj.offset} "
                                  f"reaches past its storage of {flat.shape[0]} elements")
        if not obj.size:  # a 0-d tensor (as_strided would not keep the empty shape)
            return np.array(flat[obj.offset], dtype=native)
        strides = tuple(s * flat.dtype.itemsize for s in obj.stride)
        view = np.lib.stride_tricks.as_strided(flat[obj.offset:], shape=obj.size, strides=strides, writeable=False)
        return np.ascontiguousarray(view.astype(native))
    if isinstance(obj, dict):
        return {k: _materialise(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_materialise(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_materialise(v) for v in obj)
    if isinstance(obj, (_Storage, _StorageView, _StorageType)):
        raise CheckpointError("the file holds a bare storage, not tensors")
    return obj


def _load_zip(path: pathlib.Path):
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        pickles = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
        if len(pickles) != 1:
            raise CheckpointError("a zip file without exactly one PREFIX/data.pkl record (not a torch.save file)")
        prefix = pickles[0][: -len("data.pkl")]
        order = "<"
        if prefix + "byteorder" in names:
            text = archive.read(prefix + "byteorder").decode("ascii", "replace").strip()
            if text not in ("little", "big"):
                raise CheckpointError(f"byteorder record says {text!r}")
            order = "<" if text == "little" else ">"

        def load_record(key, dtype, numel):
            name = f"{prefix}data/{key}"
            if name not in names:
                raise CheckpointError(f"the storage record {name} is missing")
            raw = archive.read(name)
            need = numel * dtype.itemsize
            if len(raw) < need:
                raise CheckpointError(f"the storage record {name} holds {len(raw)} bytes, {need} expected")
            return np.frombuffer(raw[:need], dtype.newbyteorder(order) if dtype.itemsize > 1 else dtype)

        obj = _Unpickler(io.BytesIO(archive.read(pickles[0])), {}, load_record).load()
    return obj


def _load_legacy(path: pathlib.Path):
    with open(path, "rb") as f:
        try:
            magic = _Unpickler(f, {}).load()
        except (pickle.UnpicklingError, EOFError, CheckpointError, ValueError, TypeError):
            magic = None
        if magic != _LEGACY_MAGIC:
            raise CheckpointError("neither a zip archive nor a legacy torch.save file (no magic number)")
        protocol = _Unpickler(f, {}).load()
        if protocol != _LEGACY_PROTOCOL:
            raise CheckpointError(f"legacy torch.save protocol {protocol!r} (only {_LEGACY_PROTOCOL} is read)")
        info = _Unpickler(f, {}).load()
        little = not isinstance(info, dict) or info.get("little_endian", True)
        storages: dict[str, _Storage] = {}
        obj = _Unpickler(f, storages).load()
        keys = _Unpickler(f, storages).load()
        if not isinstance(keys, list):
            raise CheckpointError("legacy file: the storage key list is missing")
        for key in keys:
            key = str(key)
            if key not in storages:
                raise CheckpointError(f"legacy file: storage {key} is listed but never used")
            storage = storages[key]
            head = f.read(8)
            if len(head) != 8:
                raise CheckpointError(f"legacy file ends before storage {key}")
            (numel,) = struct.unpack("<q" if little else ">q", head)
            if numel != storage.numel:
                raise CheckpointError(f"legacy file: storage {key} has {numel} elements, the pickle says {storage.numel}")
            need = numel * storage.dtype.itemsize
            raw = f.read(need)
            if len(raw) != need:
                raise CheckpointError(f"legacy file ends inside storage {key} ({len(raw)} of {need} bytes)")
            dtype = storage.dtype if (little or storage.dtype.itemsize == 1) else storage.dtype.newbyteorder(">")
            storage.array = np.frombuffer(raw, dtype)
    return obj


def load_torch_checkpoint(path: str | os.PathLike) -> dict:
    """Read a ``torch.save`` file into nested dicts of numpy arrays (no torch needed).

    Args:
      path: a ``.pth``/``.pt`` file in the zip (torch >= 1.6) or legacy format.

    Returns:
      the saved mapping, e.g. ``{"extractor": {"unet.path_down.0.1.3.weight": (16, 3, 5, 5) float32,
      ...}}`` for DISK's checkpoint. Tensors keep their dtype (bfloat16 via ``ml_dtypes``).

    Raises:
      FileNotFoundError: no such file. ValueError: the file is not a torch checkpoint, holds
      anything but tensors, containers and plain values, or its top level is not a mapping.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint file not found")
    try:
        obj = _load_zip(path) if zipfile.is_zipfile(path) else _load_legacy(path)
        obj = _materialise(obj)
    except CheckpointError as exc:
        raise ValueError(f"{path}: {exc}") from None
    except (pickle.UnpicklingError, EOFError, zipfile.BadZipFile, TypeError, ValueError, KeyError,
            AttributeError, IndexError, struct.error) as exc:
        raise ValueError(f"{path}: unreadable torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: the checkpoint holds a {type(obj).__name__}, not a mapping (state dict)")
    return obj
