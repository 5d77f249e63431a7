"""Builds, caches and registers the oneDNN convolution custom calls (``conv_onednn.cc``).

Needs the optional extra ``raumvo-jax[onednn]`` (PyPI's ``onednn-cpu-gomp`` and
``onednn-devel-cpu-gomp``: oneDNN's library and headers, CPU only, GNU OpenMP) and a C++17
compiler (``$CXX``, else ``g++`` / ``c++`` on the PATH). On first use the source is compiled
against oneDNN and XLA's FFI headers (``jax.ffi.include_dir()``) into
``$RAUMVO_JAX_CACHE_DIR/onednn`` (default ``$XDG_CACHE_HOME/raumvo-jax/onednn``, else
``~/.cache/raumvo-jax/onednn``) under a name holding the SHA-256 of everything the build depends
on (source, compiler and its version, flags, oneDNN and jaxlib header versions, library path):
a stale build is never loaded, and the file appears by an atomic rename, so concurrent first
uses cannot load a half-written library.

``register()`` does all of that once per process and registers the three handlers (forward
convolution, kernel gradient, input gradient) with ``jax.ffi.register_ffi_target(...,
platform="cpu")`` as :data:`FORWARD_TARGET`, :data:`WEIGHT_GRAD_TARGET` and
:data:`INPUT_GRAD_TARGET`; :class:`OneDNNUnavailable` says what is missing. Used by
:mod:`raumvo_jax.nets.onednn._conv`.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.metadata
import os
import pathlib
import shutil
import subprocess
import threading

__all__ = ["OneDNNUnavailable", "register", "FORWARD_TARGET", "WEIGHT_GRAD_TARGET", "INPUT_GRAD_TARGET",
           "INSTALL_HINT"]

FORWARD_TARGET = "raumvo_onednn_conv_forward"
WEIGHT_GRAD_TARGET = "raumvo_onednn_conv_weight_grad"
INPUT_GRAD_TARGET = "raumvo_onednn_conv_input_grad"
INSTALL_HINT = "pip install 'raumvo-jax[onednn]' (onednn-cpu-gomp and onednn-devel-cpu-gomp; Linux x86-64)"
_SOURCE = pathlib.Path(__file__).with_name("conv_onednn.cc")
_LIBRARY_DIST = "onednn-cpu-gomp"
_HEADERS_DIST = "onednn-devel-cpu-gomp"
_FLAGS = ("-O2", "-std=c++17", "-shared", "-fPIC", "-w")

_lock = threading.Lock()
_registered = False
_failed_build: "OneDNNUnavailable | None" = None  # a compile that failed: not tried again in this process


class OneDNNUnavailable(RuntimeError):
    """The oneDNN custom calls cannot be built here (oneDNN, its headers or a compiler missing)."""


def _dist_file(dist_name: str, relative_suffix: str) -> pathlib.Path:
    """The installed file of ``dist_name`` whose path ends with ``relative_suffix``."""
    try:
        dist = importlib.metadata.distribution(dist_name)
    except importlib.metadata.PackageNotFoundError:
        raise OneDNNUnavailable(f"oneDNN is not installed ({dist_name} missing): {INSTALL_HINT}") from None
    for f in dist.files or ():
        if f.name == relative_suffix.rsplit("/", 1)[-1]:  # the wheels list them relative to site-packages
            path = pathlib.Path(dist.locate_file(f)).resolve()
            if path.as_posix().endswith(relative_suffix) and path.is_file():
                return path
    raise OneDNNUnavailable(f"{dist_name} is installed but has no {relative_suffix}: reinstall it ({INSTALL_HINT})")


def _compiler() -> str:
    for name in (os.environ.get("CXX"), "g++", "c++"):
        if name and (path := shutil.which(name)):
            return path
    raise OneDNNUnavailable("no C++ compiler found to build the oneDNN custom calls (set $CXX or install g++)")


def _cache_dir() -> pathlib.Path:
    root = os.environ.get("RAUMVO_JAX_CACHE_DIR")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(xdg, "raumvo-jax")
    return pathlib.Path(root) / "onednn"


def _build_plan() -> tuple[pathlib.Path, list[str]]:
    """``(library path in the cache, compiler command without its output file)``; builds nothing."""
    import jax

    header = _dist_file(_HEADERS_DIST, "include/oneapi/dnnl/dnnl.hpp")
    include_dir = header.parents[2]
    library = _dist_file(_LIBRARY_DIST, "lib/libdnnl.so")
    ffi_include = pathlib.Path(jax.ffi.include_dir())
    cxx = _compiler()
    try:
        version = subprocess.run([cxx, "--version"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        raise OneDNNUnavailable(f"the C++ compiler {cxx} does not run: {e}") from None
    digest = hashlib.sha256()
    for part in (_SOURCE.read_bytes(), cxx.encode(), version.encode(), " ".join(_FLAGS).encode(),
                 (include_dir / "oneapi/dnnl/dnnl_version.h").read_bytes(), os.fsencode(library),
                 (ffi_include / "xla/ffi/api/c_api.h").read_bytes(), (ffi_include / "xla/ffi/api/ffi.h").read_bytes()):
        digest.update(hashlib.sha256(part).digest())
    target = _cache_dir() / f"conv_onednn-{digest.hexdigest()[:20]}.so"
    cmd = [cxx, *_FLAGS, f"-I{ffi_include}", f"-I{include_dir}", os.fspath(_SOURCE),
           f"-L{library.parent}", "-ldnnl", f"-Wl,-rpath,{library.parent}"]
    return target, cmd


def _build() -> pathlib.Path:
    """Compile (or find the cached build of) the custom calls; returns the shared library's path."""
    from raumvo_jax._atomic import atomic_path

    global _failed_build
    target, cmd = _build_plan()
    if target.is_file():
        return target
    if _failed_build is not None:
        raise _failed_build
    with atomic_path(target, suffix=".so") as tmp:
        cmd = [*cmd, "-o", tmp]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode:
            _failed_build = OneDNNUnavailable(f"building the oneDNN custom calls failed ({' '.join(cmd)}):\n"
                                              f"{out.stderr[-2000:]}")
            raise _failed_build
    return target


def register() -> None:
    """Build if needed, load and register the custom calls for the CPU platform (once per process)."""
    global _registered
    with _lock:
        if not _registered:
            import jax

            library = ctypes.CDLL(os.fspath(_build()))
            jax.ffi.register_ffi_target(FORWARD_TARGET, jax.ffi.pycapsule(library.RaumvoConvForward), platform="cpu")
            jax.ffi.register_ffi_target(WEIGHT_GRAD_TARGET, jax.ffi.pycapsule(library.RaumvoConvWeightGrad),
                                        platform="cpu")
            jax.ffi.register_ffi_target(INPUT_GRAD_TARGET, jax.ffi.pycapsule(library.RaumvoConvInputGrad),
                                        platform="cpu")
            _registered = True
