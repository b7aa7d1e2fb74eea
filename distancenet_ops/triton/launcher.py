"""Eager launches of the backend's compiled Triton kernels, past Triton's per-call launch path.

Why: at DistanceNet's smaller shapes a Triton launch costs the host more than the kernel costs the GPU. Each call of
`kernel[grid](*args)` builds the autotuner's key from every argument, binds and specialises every argument in the
JIT, turns the specialisation into a string key and reads Triton's knobs, before the driver's launch (13 us a
launch on an H200 host, where one forward+backward of the op spent ~2 ms on the host; notes v3.23). The
`CompiledKernel` that the JIT picks depends only on what it specialises on (each tensor's dtype and 16-byte
alignment, each integer's being 1, a multiple of 16, and its width) and on the constexprs, and the autotuner's pick
only on its key's arguments and the tensors' dtypes. `LaunchCache` keys a call on exactly those, finer where that
is cheaper, remembers the kernel and config the normal path ran for the first call with that key, and launches
later calls through `CompiledKernel[grid](*args, stream=...)`, which keeps Triton's launch hooks and its scratch
allocation for on-device descriptors.

Only for eager launches: under tracing (torch.compile, make_fx) the caller records the launch through wrap_triton.
Not used by Triton's interpreter, which compiles nothing.
"""

import threading

import torch
import triton


def _tensor_signature(arg):
    return arg.dtype, arg.data_ptr() % 16 == 0


def _int_signature(arg):
    if -0x80000000 <= arg < 0x80000000:  # i32: 1 (a constant), a multiple of 16, or any other
        return 1 if arg == 1 else 16 if arg % 16 == 0 else 0
    return "i64" if arg < 2 ** 63 else "u64", arg % 16 == 0


# by exact type, the common case (a launch's ~20 strides and sizes): 4 us a FlowNetC launch's 23 arguments on the
# 2-core CPU against 9 us through isinstance() for each
_SIGNATURES = {torch.Tensor: _tensor_signature, int: _int_signature, float: lambda arg: "fp32",
               bool: lambda arg: ("i1", arg)}


def argument_signature(arg):
    """What Triton's JIT specialises `arg` on, or a finer key; None for an argument this cache does not handle."""
    exact = _SIGNATURES.get(type(arg))
    if exact is not None:
        return exact(arg)
    if isinstance(arg, torch.Tensor):  # (a subclass: nn.Parameter)
        return _tensor_signature(arg)
    if isinstance(arg, bool):  # (before int: bool is an int)
        return "i1", arg
    if isinstance(arg, int):
        return _int_signature(arg)
    if isinstance(arg, float):
        return "fp32"
    return None


class _Entry:
    __slots__ = ("compiled", "constants", "meta", "configs", "tune_key", "config")

    def __init__(self, compiled, constants, meta, configs=None, tune_key=None, config=None):
        self.compiled = compiled  # the CompiledKernel
        self.constants = constants  # the constexpr values after the runtime arguments, in parameter order
        self.meta = meta  # the constexprs by name, what the grid functions read
        # an autotuner's candidates, its key for this call (None with one candidate) and its pick: a hit needs the
        # autotuner to still pick that config (its candidates replaced, as the tests do, or its picks forgotten
        # and tuned again, as the benchmarks' variants do, make the call miss)
        self.configs, self.tune_key, self.config = configs, tune_key, config

    def still_picked(self, kernel) -> bool:
        if self.configs is None:
            return True
        if kernel.configs is not self.configs:
            return False
        picked = kernel.cache.get(self.tune_key) if self.tune_key is not None else self.configs[0]
        if picked is not self.config:
            return False
        kernel.best_config = picked  # (as the autotuner's own run sets it: the benchmarks report it)
        return True


def _tune_key(kernel, args, meta):
    """The key the Triton autotuner files its pick under for this call (Triton 3.6 to 3.9 build it alike: the key
    arguments' values, then every tensor argument's dtype); a wrong guess only makes every call miss."""
    named = {name: value for name, value in {**dict(zip(kernel.arg_names, args)), **meta}.items()
             if name in kernel.arg_names}
    return (tuple(named[name] for name in kernel.keys if name in named)
            + tuple(str(value.dtype) for value in named.values() if hasattr(value, "dtype")))


def _jit_function(kernel):
    """The JITFunction under an Autotuner (or the kernel itself), or None for any other wrapper."""
    fn = kernel.fn if isinstance(kernel, triton.runtime.Autotuner) else kernel
    return fn if isinstance(fn, triton.runtime.JITFunction) else None


class LaunchCache:
    """Launches of one or more Triton kernels, cached per call signature (see the module docstring).

    launch() returns True when it launched from the cache; False means the caller launches through Triton and
    hands the result to remember(), which files it under the key launch() computed (kept per thread)."""

    def __init__(self):
        self._entries = {}
        self._local = threading.local()
        self._driver = None
        self._tune_positions = {}

    def __len__(self):
        return len(self._entries)

    def clear(self):
        self._entries.clear()

    def _key(self, kernel, args, meta):
        positions = self._tune_positions.get(id(kernel))
        if positions is None:
            positions = ()
            if isinstance(kernel, triton.runtime.Autotuner):
                names = kernel.arg_names[:len(args)]
                positions = tuple(names.index(name) for name in kernel.keys if name in names)
            self._tune_positions[id(kernel)] = positions
        signature = tuple(map(argument_signature, args))
        if None in signature:
            return None
        if self._driver is None:
            self._driver = triton.runtime.driver.active
        device = self._driver.get_current_device()
        return (id(kernel), device, tuple(meta.items()), signature, tuple(args[i] for i in positions))

    def launch(self, kernel, grid, args, meta) -> bool:
        key = self._key(kernel, args, meta)
        self._local.pending = key
        entry = self._entries.get(key) if key is not None else None
        if entry is None or not entry.still_picked(kernel):
            return False
        grid = grid(entry.meta) if callable(grid) else grid
        grid = tuple(grid) + (1,) * (3 - len(grid))
        stream = self._driver.get_current_stream(key[1])
        entry.compiled[grid](*args, *entry.constants, stream=stream)
        return True

    def remember(self, kernel, args, meta, compiled) -> None:
        """Keep `compiled`, what Triton returned for the launch launch() last declined on this thread."""
        key, self._local.pending = getattr(self._local, "pending", None), None
        fn = _jit_function(kernel)
        if key is None or fn is None or not hasattr(compiled, "function") or not hasattr(compiled, "__getitem__"):
            return  # (a future of an asynchronous compile, or a Triton without this API: not cached)
        constants, tuning = dict(meta), {}
        if isinstance(kernel, triton.runtime.Autotuner):
            config = kernel.best_config
            if config.pre_hook is not None:
                return
            tune_key = _tune_key(kernel, args, meta) if len(kernel.configs) > 1 else None
            if tune_key is not None and kernel.cache.get(tune_key) is not config:
                return  # (not the autotuner's key after all: nothing to check a hit against)
            constants.update(config.kwargs)
            tuning = dict(configs=kernel.configs, tune_key=tune_key, config=config)
        names = fn.arg_names
        tail = names[len(args):]
        if (set(tail) != set(constants) or any(param.is_constexpr for param in fn.params[:len(args)])
                or not all(param.is_constexpr for param in fn.params[len(args):])):
            return  # the runtime arguments are not all positional, or a constexpr is missing: not cached
        self._entries[key] = _Entry(compiled, tuple(constants[name] for name in tail), constants, **tuning)
