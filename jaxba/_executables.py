"""Compiled solvers kept on disk and found again without tracing the solve.

JAX's persistent compilation cache keys an executable by its lowered program, so a hit still
traces and lowers the whole LM loop first: 0.7-0.9 s of a 1.3-2.1 s warm-cache call on problem-49
(`bench/incremental.py`), where the solve itself takes 0.2-1 s. jaxba knows what its program
depends on: the kind of the arguments (classes, static values, array shapes and dtypes), jaxba's
own source and module constants, the versions of what it traces through, the jax configuration,
XLA's flags and the machine (its CPU's instruction set). A key made of those finds the
executable before anything is traced. A function counts by its name only where its module
holds it under that name (not a closure, not a wrapper that copied the name); arrays held in
the program count by value; a stored payload is checked against its checksum before XLA reads
it; and a compiled solve refuses arguments of another kind.

The cache is on where JAX's is (``jax_compilation_cache_dir`` set, ``jax_enable_compilation_cache``
true) and the default backend is the CPU. It keeps its files in a ``jaxba-executables`` folder
inside that directory. A solve whose arguments hold anything without a stable description (a
residual, loss or callback defined outside jaxba, equinox, lineax, optimistix and jax; an array
on another device) goes through JAX's cache as before. One whose program calls back to Python
(a time limit) is compiled and kept in memory only. A file that cannot be read is reported once
and replaced.
"""

import contextlib
import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import os
import pickle
import platform
import re
import sys
import threading
import types
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Callable, Optional

import equinox as eqx
import jax
import jax.extend
import jax.monitoring
import numpy as np

from ._files import write_atomically

FOLDER = "jaxba-executables"
# Packages whose functions and classes are described by their name: their code is fixed by the
# versions in the key (jaxba's by a hash of its source).
TRUSTED = ("jaxba", "jax", "jaxlib", "equinox", "lineax", "optimistix", "jaxtyping", "numpy")
# Executables held in memory, most recently used last; each is a few MB.
MEMORY_SLOTS = 64

_memory: "OrderedDict[str, _Executable]" = OrderedDict()
_memory_lock = threading.Lock()  # solves may be called from several threads
_warned: set = set()
# How each executable asked for in this process was found ("memory", "disk") or made.
counts = {"memory": 0, "disk": 0, "compiled": 0}


class _Unkeyable(Exception):
    """The arguments hold something whose description could name two different programs."""


class _ArraySlot:
    """Where an output array goes in `_Executable.out_skeleton` (a class of its own, so that
    nothing else in the output is mistaken for one)."""

    __slots__ = ()


def _is_slot(x) -> bool:
    return isinstance(x, _ArraySlot)


class _Executable:
    """A compiled flat function of the arguments' array leaves, and the output's skeleton (its
    pytree with an `_ArraySlot` for every array) to rebuild the output from its leaves. The
    skeleton is kept rather than the output's treedef: equinox's treedefs hold sentinel objects
    that do not survive pickling."""

    def __init__(self, compiled: Callable, out_skeleton):
        self.compiled = compiled
        self.out_skeleton = out_skeleton
        dynamic, self._out_static = eqx.partition(out_skeleton, _is_slot, is_leaf=_is_slot)
        self._out_treedef = jax.tree_util.tree_structure(dynamic, is_leaf=_is_slot)

    def __call__(self, leaves):
        out = self.compiled(*leaves)
        return eqx.combine(jax.tree_util.tree_unflatten(self._out_treedef, out), self._out_static)


def directory() -> Optional[Path]:
    """Where the executables are kept, or None while JAX's persistent cache is off or the
    default backend is not the CPU (the only one this was tested on; elsewhere JAX's cache
    keeps the solvers, as before)."""
    cache_dir = jax.config.jax_compilation_cache_dir
    if (not cache_dir or not jax.config.jax_enable_compilation_cache or "://" in str(cache_dir)
            or jax.config.jax_compilation_cache_max_size == 0 or jax.default_backend() != "cpu"):
        return None
    # Debugging runs the solve as the settings ask (op by op, or checked for NaNs).
    if jax.config.jax_disable_jit or jax.config.jax_debug_nans or jax.config.jax_debug_infs:
        return None
    return Path(cache_dir).expanduser() / FOLDER


def cached(function: Callable, args: tuple, compiler_options: dict) -> Optional[Callable]:
    """``function(*args)`` compiled once per kind of `args` and kept on disk: a callable of
    ``args`` (the same kind) that runs it, or None where this cache does not apply (it is off,
    or `args` have no stable description); `function` is a module-level function of jaxba.
    The callable's ``origin`` says where the executable came from: "memory", "disk" (an
    earlier process compiled it) or "compiled"."""
    folder = directory()
    if folder is None:
        return None
    try:
        key = _key(function, args, compiler_options)
    except _Unkeyable:
        return None
    with _memory_lock:
        executable, origin = _memory.get(key), "memory"
        if executable is not None:
            _memory.move_to_end(key)
    if executable is None:
        executable, origin = _load(folder, key), "disk"
        if executable is None:
            executable, origin = _compile(folder, key, function, args, compiler_options), "compiled"
    with _memory_lock:
        _memory[key] = executable
        while len(_memory) > MEMORY_SLOTS:
            _memory.popitem(last=False)
        counts[origin] += 1

    def run(*same_kind_args):
        if not (len(same_kind_args) == len(args) and all(a is b for a, b in zip(same_kind_args, args))):
            try:
                same = _key(function, same_kind_args, compiler_options) == key
            except _Unkeyable:
                same = False
            if not same:
                raise ValueError("this compiled solve was compiled for arguments of another kind (other "
                                 "shapes, dtypes, residual or settings); compile one for these.")
        return executable(jax.tree_util.tree_leaves(eqx.filter(same_kind_args, eqx.is_array)))

    run.origin = origin
    return run


def _compile(folder, key, function, args, compiler_options) -> _Executable:
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    skeleton = []

    def flat(*leaves):
        out = function(*eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static))
        skeleton.append(jax.tree_util.tree_map(lambda x: _ArraySlot() if eqx.is_array(x) else x, out))
        return jax.tree_util.tree_leaves(eqx.filter(out, eqx.is_array))

    # JAX's cache names its entries after the function: "jit_solve-…" for `_solve_impl`.
    flat.__name__ = function.__name__.strip("_").removesuffix("_impl")
    lowered = jax.jit(flat).trace(*leaves).lower()
    # Compiled here, not taken from JAX's cache: an executable that JAX loaded from its cache
    # and this module serialised again could not be run by a later process ("Function
    # bitcast_concatenate_fusion.6 not found"). JAX's cache is not written either (the copy
    # would only be read back by this path), and an executable it hands over is not stored.
    _listen_for_jax_cache_hits()
    _compiling.hit = False
    with _no_jax_cache_writes():
        compiled = lowered.compile(compiler_options)
    executable = _Executable(compiled, skeleton[0])
    if not _compiling.hit and _storable(lowered):
        _store(folder, key, compiled, executable)
    return executable


_compiling = threading.local()  # .hit: whether JAX's cache answered this thread's compilation


@functools.cache
def _listen_for_jax_cache_hits() -> None:
    def on_event(event, **_):
        if event == "/jax/compilation_cache/cache_hits":
            _compiling.hit = True

    jax.monitoring.register_event_listener(on_event)


def _no_jax_cache_writes():
    """A context in which this thread's compilations are not written to JAX's cache: JAX keeps
    none that compiled in less than its minimum time."""
    try:
        from jax._src import config

        return config.persistent_cache_min_compile_time_secs(float("inf"))
    except Exception:  # noqa: BLE001 - then JAX keeps a copy too, which does no harm
        return contextlib.nullcontext()


def _storable(lowered) -> bool:
    """Whether a later process can run the program without lowering it: no host callbacks or
    effects (their Python side lives in this process only), and custom calls only into LAPACK
    (`_prepare_lapack`). Unknown (a jax without these fields): not stored."""
    compile_args = getattr(getattr(lowered, "_lowering", None), "compile_args", None)
    if not isinstance(compile_args, dict) or any(
            compile_args.get(name, True) for name in ("host_callbacks", "ordered_effects", "unordered_effects")):
        return False
    targets = set(re.findall(r"custom_call @([\w.]+)", lowered.as_text()))
    return all(target.startswith("lapack_") for target in targets)


@functools.cache
def _prepare_lapack() -> None:
    """Point jax's LAPACK kernels at SciPy's LAPACK, which jax does when it first lowers a
    linear-algebra operation: a loaded program that calls them before that crashes."""
    try:
        from jax._src.lax.linalg import initialize_lapack

        initialize_lapack()
    except ImportError:
        jax.jit(jax.numpy.linalg.cholesky).lower(np.eye(2))


def _store(folder: Path, key: str, compiled, executable: _Executable) -> None:
    from jax.experimental import serialize_executable

    try:
        payload, in_tree, out_tree = serialize_executable.serialize(compiled)
        blob = pickle.dumps(dict(key=key, payload=payload, payload_sha256=hashlib.sha256(payload).hexdigest(),
                                 in_tree=in_tree, out_tree=out_tree, out_skeleton=executable.out_skeleton))
    except Exception as error:  # noqa: BLE001 - what cannot be serialised is compiled again
        _warn_once(f"serialise:{type(error).__name__}", f"jaxba: this solver cannot be kept on disk "
                   f"({type(error).__name__}: {error}); it is compiled again in the next process.")
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
        # All or nothing (another process reading the file sees all of it or none, also after a
        # crash), and never through a symbolic link.
        write_atomically(folder / f"{key}.pkl", blob, overwrite=True)
        _evict(folder, jax.config.jax_compilation_cache_max_size)
    except OSError as error:
        _warn_once(f"write:{folder}", f"jaxba: cannot write compiled solvers to {folder} ({error}); "
                   f"they are compiled again in the next process.")


def _evict(folder: Path, max_bytes: int) -> None:
    """Delete the least recently used executables until the folder holds at most `max_bytes`
    (JAX's ``jax_compilation_cache_max_size``, which bounds JAX's own entries the same way; -1:
    no bound). A load marks its file as used."""
    if max_bytes < 0:
        return
    files = []
    for path in folder.glob("*.pkl"):
        try:
            status = path.stat()
        except FileNotFoundError:  # evicted by another process meanwhile
            continue
        files.append((status.st_mtime, status.st_size, path))
    files.sort(key=lambda f: f[0])
    total = sum(size for _, size, _ in files)
    for _, size, path in files[:-1]:  # the newest is the one just stored
        if total <= max_bytes:
            break
        path.unlink(missing_ok=True)
        total -= size


def _load(folder: Path, key: str) -> Optional[_Executable]:
    path = folder / f"{key}.pkl"
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as error:
        _warn_once(f"read:{path}", f"jaxba: cannot read the compiled solver {path} ({error}); compiling it.")
        return None
    from jax.experimental import serialize_executable

    try:
        stored = pickle.loads(blob)
        if stored["key"] != key:
            raise ValueError("the file holds another key")
        # A damaged payload would reach XLA's deserialiser, which trusts it.
        if hashlib.sha256(stored["payload"]).hexdigest() != stored["payload_sha256"]:
            raise ValueError("the executable's checksum does not match")
        _prepare_lapack()
        compiled = serialize_executable.deserialize_and_load(stored["payload"], stored["in_tree"], stored["out_tree"])
        executable = _Executable(compiled, stored["out_skeleton"])
    except Exception as error:  # noqa: BLE001 - a damaged or foreign file is compiled afresh
        _warn_once(f"load:{path}", f"jaxba: the compiled solver {path} could not be loaded "
                   f"({type(error).__name__}: {error}); compiling it again and replacing the file.")
        return None
    try:
        os.utime(path)  # used now: the last to be evicted (`_evict`)
    except OSError:
        pass
    return executable


def _warn_once(tag: str, message: str) -> None:
    if tag not in _warned:
        _warned.add(tag)
        warnings.warn(message, RuntimeWarning, stacklevel=4)


def _key(function, args, compiler_options) -> str:
    environment = _environment()
    if environment is None:
        raise _Unkeyable
    tokens = [environment, repr(sorted(jax.config.values.items())), _trace_context(),
              repr(sorted(compiler_options.items())), _module_constants()]
    _describe(function, tokens)
    _describe(args, tokens)
    return hashlib.sha256("\x00".join(tokens).encode()).hexdigest()[:40]


_engine_modules: tuple = ()


def record_engine_modules() -> None:
    """Note the jaxba modules loaded by now (called at the end of ``import jaxba``): whatever
    else a process imports later (the command line, readers), this set is the same in every
    process, and so are the keys built from their constants."""
    global _engine_modules
    _engine_modules = tuple(sorted(name for name in sys.modules if name == "jaxba" or name.startswith("jaxba.")))


def _module_constants() -> str:
    """The constants of jaxba's modules (chunk sizes, thresholds) as they are now: read while
    tracing, and changed by tests and benchmarks that set them."""
    values = []
    for name in _engine_modules:
        for attribute, value in sorted(vars(sys.modules[name]).items()):
            # Not the private ones: `_solve._CLOCK_EPOCH` is this process's start on the clock.
            if attribute.isupper() and not attribute.startswith("_") and type(value) in (bool, int, float, str):
                values.append(f"{name}.{attribute}={value!r}")
    return ";".join(values)


def _trace_context() -> str:
    # Thread-local settings (`with jax.default_matmul_precision(...)`) that jax.jit keys on too.
    # Outside any trace its objects (the axis environment) are empty; their reprs hold addresses.
    try:
        from jax._src import config

        context = config.trace_context()
    except Exception as error:  # noqa: BLE001 - without it no key is sound
        raise _Unkeyable from error
    return repr([type(item).__name__ if " at 0x" in repr(item) else item for item in context])


def _source_digest() -> Optional[str]:
    """A hash of jaxba's source as imported: taken when this module is imported (with the rest
    of jaxba), so that a file edited afterwards cannot file this process's programs under the
    edited code's key. None where no source is found."""
    digest = hashlib.sha256()
    package = Path(__file__).resolve().parent
    paths = sorted(package.rglob("*.py"))
    for path in paths:
        digest.update(str(path.relative_to(package)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest() if paths else None


_SOURCE = _source_digest()


@functools.cache
def _environment() -> Optional[str]:
    """What fixes the program besides its arguments: versions, jaxba's source, XLA's flags (read
    when its backend started, which it has by now), the machine. None where the source or the
    CPU's features cannot be read."""
    versions = []
    for name in ("jax", "jaxlib", "equinox", "lineax", "optimistix", "jaxtyping", "numpy", "ml_dtypes"):
        module = sys.modules.get(name)
        version = getattr(module, "__version__", None)
        if version is None:
            try:
                version = importlib.metadata.version(name)
            except importlib.metadata.PackageNotFoundError:
                version = "?"
        versions.append(f"{name}={version}")
    device = jax.devices()[0]
    backend = jax.extend.backend.get_backend()
    cpu = _cpu_flags()
    if _SOURCE is None or cpu is None:
        return None
    return "\x00".join([*versions, _SOURCE, sys.version, platform.machine(), cpu, os.environ.get("XLA_FLAGS", ""),
                        device.platform, device.device_kind, backend.platform_version,
                        str(jax.device_count())])


def _cpu_flags() -> Optional[str]:
    """The CPU's instruction-set features (Linux's /proc/cpuinfo), or None. An executable for the
    CPU is built for this CPU's instruction set: a cache directory shared between machines must
    not hand it to another, and without the features nothing tells them apart."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return None


def _trusted(module: Optional[str]) -> bool:
    return bool(module) and module.split(".")[0] in TRUSTED


def _describe(x, tokens: list, static: bool = False) -> None:
    """Append a description of `x` to `tokens` that differs wherever the programs would: the
    pytree structure, every static value, every traced array's shape and dtype. `static`: `x`
    is held in the program (an equinox static field, or inside a value that is no pytree), so
    its arrays count by value. Raises `_Unkeyable` for what it cannot describe so."""
    if x is None or type(x) in (bool, int, float, complex, str, bytes):
        tokens.append(f"{type(x).__name__}:{x!r}")
    elif isinstance(x, jax.Array):
        if static or isinstance(x, jax.core.Tracer):
            raise _Unkeyable
        # Compiled for the default device only, unsharded.
        sharding = x.sharding
        if not isinstance(sharding, jax.sharding.SingleDeviceSharding) or sharding.device_set != {jax.devices()[0]}:
            raise _Unkeyable
        tokens.append(f"array:{x.shape}:{x.dtype}:{x.weak_type}:{sharding.memory_kind}")
    elif isinstance(x, (np.ndarray, np.generic)):
        if x.dtype == object:
            raise _Unkeyable  # its bytes are pointers
        value = f":{hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()}" if static else ""
        tokens.append(f"ndarray:{type(x).__name__}:{np.shape(x)}:{x.dtype}:{getattr(x, 'weak_type', False)}{value}")
    elif type(x) in (tuple, list):
        tokens.append(f"{type(x).__name__}:{len(x)}")
        for item in x:
            _describe(item, tokens, static)
    elif type(x) is dict:
        keys = sorted(x)
        if not all(type(k) is str for k in keys):
            raise _Unkeyable
        tokens.append(f"dict:{keys!r}")
        for k in keys:
            _describe(x[k], tokens, static)
    elif isinstance(x, np.dtype):
        tokens.append(f"dtype:{x}")
    elif isinstance(x, type):
        _require_trusted(x)
        tokens.append(f"type:{x.__module__}.{x.__qualname__}")
    elif isinstance(x, enum.Enum):
        _require_trusted(type(x))
        tokens.append(f"enum:{type(x).__module__}.{type(x).__qualname__}.{x.name}")
    elif type(x) in (functools.partial, jax.tree_util.Partial):
        tokens.append(f"partial:{type(x).__name__}")
        _describe((x.func, x.args, dict(x.keywords)), tokens, static or jax.tree_util.all_leaves([x]))
    elif isinstance(x, types.MethodType):
        tokens.append(f"method:{x.__func__.__qualname__}")
        _describe(x.__func__, tokens, static)
        _describe(x.__self__, tokens, True)
    elif isinstance(x, (types.FunctionType, types.BuiltinFunctionType)) or type(x).__name__ in (
            "PjitFunction", "ufunc", "custom_jvp", "custom_vjp"):
        module, name = getattr(x, "__module__", None), getattr(x, "__qualname__", None) or getattr(x, "__name__", None)
        # Only a function that its module holds under its name is that name: a closure may hold
        # anything, and a wrapper (functools.wraps: jax.vmap, jax.jit, decorators) copies the
        # name of what it wraps.
        if not _trusted(module) or not name or "<" in name or _named_object(module, name) is not x:
            raise _Unkeyable
        tokens.append(f"function:{type(x).__qualname__}:{module}.{name}")
    elif dataclasses.is_dataclass(x):
        _require_trusted(type(x))
        tokens.append(f"object:{type(x).__module__}.{type(x).__qualname__}")
        # A dataclass that is no pytree (a leaf) is held whole in the program.
        held = static or jax.tree_util.all_leaves([x])
        for field in dataclasses.fields(x):
            tokens.append(f"field:{field.name}")
            _describe(getattr(x, field.name, None), tokens, held or bool(field.metadata.get("static")))
    elif isinstance(x, tuple) and hasattr(x, "_fields"):  # a namedtuple
        _require_trusted(type(x))
        tokens.append(f"namedtuple:{type(x).__module__}.{type(x).__qualname__}")
        for item in x:
            _describe(item, tokens, static)
    else:
        raise _Unkeyable


def _named_object(module: str, qualname: str):
    target = sys.modules.get(module)
    for part in qualname.split("."):
        target = getattr(target, part, None)
    return target


def _require_trusted(cls: type) -> None:
    if not _trusted(cls.__module__) or "<" in cls.__qualname__:
        raise _Unkeyable
