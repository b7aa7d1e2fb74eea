"""distancenet_ops/triton/launcher.py without a GPU: which calls share a cached launch and which must not, what a
cached launch hands the compiled kernel, and that the correlation op's _launch uses it only for eager launches.

A launch from the cache must run exactly the kernel Triton would have picked: a call that differs in anything the
JIT specialises on (dtype, 16-byte alignment, an integer being 1 or a multiple of 16, its width), in a constexpr or
in the autotuner's key must miss. The GPU suite (tests/test_correlation*.py on the device) checks the values.
"""

import threading

import pytest

triton = pytest.importorskip("triton")
torch = pytest.importorskip("torch")
launcher = pytest.importorskip("distancenet_ops.triton.launcher")
triton_correlation = pytest.importorskip("distancenet_ops.triton.correlation")
import triton.language as tl  # noqa: E402
from torch._library.triton import set_wrap_triton_enabled  # noqa: E402

from test_correlation_triton_compile import sm90_jit  # noqa: E402,F401  (the fixture)


@triton.jit
def _scale(x_ptr, y_ptr, factor, n, C, BLOCK: tl.constexpr, MODE: tl.constexpr):
    offsets = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    ok = offsets < n
    tl.store(y_ptr + offsets, tl.load(x_ptr + offsets, mask=ok) * factor, mask=ok)


_scale_tuned = triton.autotune(configs=[triton.Config({"BLOCK": 64}), triton.Config({"BLOCK": 128})],
                               key=["C"])(_scale)


class FakeDriver:
    def __init__(self):
        self.device, self.streams = 0, {0: 1000, 1: 1001}

    def get_current_device(self):
        return self.device

    def get_current_stream(self, device):
        return self.streams[device]


class FakeCompiled:
    """What the cache needs of a CompiledKernel: `function` and `[grid](*args, stream=)`; records the launches."""

    function = None

    def __init__(self):
        self.launches = []

    def __getitem__(self, grid):
        return lambda *args, stream=None: self.launches.append((grid, args, stream))


@pytest.fixture(autouse=True)
def fresh_autotuner(monkeypatch):
    """The tuned kernel's picks and candidates as the test leaves them are the test's own."""
    monkeypatch.setattr(_scale_tuned, "cache", {})
    monkeypatch.setattr(_scale_tuned, "configs", list(_scale_tuned.configs))


@pytest.fixture
def cache():
    cache = launcher.LaunchCache()
    cache._driver = FakeDriver()
    return cache


def scale_args(n=256, offset=0, C=32, factor=2.0, dtype=torch.float32):
    x = torch.zeros(n + offset, dtype=dtype)[offset:]
    return (x, torch.zeros(n, dtype=dtype), factor, n, C)


def fill(cache, kernel, args, meta, config=None):
    """The first call of a signature: the cache declines, the caller launches through Triton and hands it over
    (for the autotuner: with `config` its pick, filed under its key, C's value and the tensors' dtypes)."""
    assert not cache.launch(kernel, lambda meta: (1,), args, meta)
    if config is not None:
        kernel.best_config = config
        kernel.cache[(args[4], str(args[0].dtype), str(args[1].dtype))] = config
    compiled = FakeCompiled()
    cache.remember(kernel, args, meta, compiled)
    return compiled


def test_a_second_call_launches_the_remembered_kernel_with_every_parameter_in_order(cache):
    args, meta = scale_args(), {"BLOCK": 64, "MODE": "a"}
    compiled = fill(cache, _scale, args, meta)
    assert len(cache) == 1
    grids = []
    other = scale_args(n=512, factor=3.0)  # another size and factor: the same specialisation (512 % 16 == 0)
    assert cache.launch(_scale, lambda meta: grids.append(dict(meta)) or (4, 2), other, meta)
    assert grids == [{"BLOCK": 64, "MODE": "a"}]
    (grid, launched, stream), = compiled.launches
    assert grid == (4, 2, 1) and stream == 1000
    assert launched[:5] == other and launched[5:] == (64, "a")


def test_the_autotuners_config_joins_the_constexprs(cache):
    args, meta = scale_args(), {"MODE": "a"}
    compiled = fill(cache, _scale_tuned, args, meta, config=_scale_tuned.configs[1])
    assert cache.launch(_scale_tuned, (3,), args, meta)
    (grid, launched, _), = compiled.launches
    assert grid == (3, 1, 1) and launched[5:] == (128, "a")


@pytest.mark.parametrize("change", ["misaligned", "dtype", "n is 1", "n not a multiple of 16", "n past int32",
                                    "tuning key", "constexpr", "device"])
def test_what_the_jit_or_the_autotuner_tells_apart_misses(cache, change):
    kernel = _scale_tuned
    args, meta = scale_args(), {"MODE": "a"}
    fill(cache, kernel, args, meta, config=kernel.configs[0])
    other, other_meta = {
        "misaligned": (scale_args(offset=1), meta),  # 4 bytes in: no longer 16-byte aligned
        "dtype": (scale_args(dtype=torch.float16), meta),
        "n is 1": (scale_args(n=1), meta),
        "n not a multiple of 16": (scale_args(n=250), meta),
        "n past int32": (scale_args()[:3] + (2 ** 32, 32), meta),
        "tuning key": (scale_args(C=48), meta),  # C in the autotuner's key: another pick, though 48 % 16 == 0
        "constexpr": (args, {"MODE": "b"}),
        "device": (args, meta),
    }[change]
    if change == "device":
        cache._driver.device = 1
    assert not cache.launch(kernel, (1,), other, other_meta)


def test_what_neither_tells_apart_hits(cache):
    args, meta = scale_args(n=250), {"BLOCK": 64, "MODE": "a"}
    fill(cache, _scale, args, meta)
    assert cache.launch(_scale, (1,), scale_args(n=254, C=48, factor=-1.0), meta)  # C is no tuning key here


def test_arguments_it_cannot_key_are_never_cached(cache):
    args, meta = scale_args()[:4] + ([32],), {"BLOCK": 64, "MODE": "a"}
    fill(cache, _scale, args, meta)
    assert len(cache) == 0 and not cache.launch(_scale, (1,), args, meta)


def test_a_constexpr_passed_positionally_or_missing_is_not_cached(cache):
    args = scale_args()
    fill(cache, _scale, args, {"BLOCK": 64})  # MODE missing: Triton would have refused the call
    fill(cache, _scale, args + (64,), {"MODE": "a"})  # BLOCK positional
    assert len(cache) == 0


def test_a_pending_key_belongs_to_its_thread(cache):
    args, meta = scale_args(), {"BLOCK": 64, "MODE": "a"}
    assert not cache.launch(_scale, (1,), args, meta)
    other = threading.Thread(target=lambda: cache.launch(_scale, (1,), scale_args(n=250), meta))
    other.start()
    other.join()
    cache.remember(_scale, args, meta, FakeCompiled())
    assert cache.launch(_scale, (1,), args, meta)
    assert not cache.launch(_scale, (1,), scale_args(n=250), meta)


def test_it_keeps_what_the_jit_returns(sm90_jit, cache):
    """The installed Triton's CompiledKernel (compiled for sm_90 here, never loaded) has what the cache needs."""
    kernel = sm90_jit(_scale)
    args, meta = scale_args(), {"BLOCK": 64, "MODE": "a"}
    assert not cache.launch(kernel, (1,), args, meta)
    cache.remember(kernel, args, meta, kernel.warmup(*args, grid=(1,), **meta))
    assert len(cache) == 1


def test_the_ops_launch_uses_the_cache_only_where_the_launch_runs_now(monkeypatch):
    """_launch: an eager launch of an autotuned kernel (wrap_triton disabled, as inside the op or
    CorrelationTritonFunction) goes through LAUNCHES after its first; a traced one (wrap_triton enabled), a plain
    JIT kernel's and EAGER "op"'s never do."""
    cache = launcher.LaunchCache()
    cache._driver = FakeDriver()
    monkeypatch.setattr(triton_correlation, "LAUNCHES", cache)
    monkeypatch.setattr(triton_correlation, "INTERPRETED", False)
    monkeypatch.setattr(triton_correlation, "EAGER", "direct")
    through_triton, compiled = [], FakeCompiled()
    monkeypatch.setattr(triton_correlation, "wrap_triton",
                        lambda kernel: {(1,): lambda *args, **meta: through_triton.append(args) or compiled})
    monkeypatch.setattr(triton_correlation, "COMPILE_THREADS", 1)
    _scale_tuned.configs = _scale_tuned.configs[:1]  # (one candidate: the autotuner's pick needs no tuning here)
    _scale_tuned.best_config = _scale_tuned.configs[0]
    args, meta = scale_args(), {"MODE": "a"}
    triton_correlation._launch(_scale_tuned, (1,), *args, **meta)  # wrap_triton enabled: a tracer's launch
    assert len(through_triton) == 1 and len(cache) == 0
    with set_wrap_triton_enabled(False):
        triton_correlation._launch(_scale_tuned, (1,), *args, **meta)
        triton_correlation._launch(_scale_tuned, (1,), *args, **meta)
        assert len(through_triton) == 2 and len(compiled.launches) == 1
        triton_correlation._launch(_scale, (1,), *args, BLOCK=64, **meta)  # a plain JIT kernel: Triton's launch
        triton_correlation._launch(_scale, (1,), *args, BLOCK=64, **meta)
    assert len(through_triton) == 4 and len(cache) == 1
    monkeypatch.setattr(triton_correlation, "EAGER", "op")
    with set_wrap_triton_enabled(False):
        triton_correlation._launch(_scale_tuned, (1,), *args, **meta)
    assert len(through_triton) == 5 and len(compiled.launches) == 1


@pytest.mark.parametrize("change", ["candidates replaced", "picks forgotten", "another pick"])
def test_a_hit_needs_the_autotuner_to_still_pick_its_config(cache, change):
    args, meta = scale_args(), {"MODE": "a"}
    fill(cache, _scale_tuned, args, meta, config=_scale_tuned.configs[0])
    assert cache.launch(_scale_tuned, (1,), args, meta)
    if change == "candidates replaced":  # as the tests of one candidate do
        _scale_tuned.configs = [_scale_tuned.configs[1]]
    elif change == "picks forgotten":  # as bench_correlation.forget_tunings does
        _scale_tuned.cache.clear()
    else:
        _scale_tuned.cache[(32, "torch.float32", "torch.float32")] = _scale_tuned.configs[1]
    assert not cache.launch(_scale_tuned, (1,), args, meta)


def test_one_candidate_needs_no_tuning_key(cache):
    _scale_tuned.configs = [_scale_tuned.configs[1]]
    args, meta = scale_args(), {"MODE": "a"}
    assert not cache.launch(_scale_tuned, (1,), args, meta)
    _scale_tuned.best_config = _scale_tuned.configs[0]
    compiled = FakeCompiled()
    cache.remember(_scale_tuned, args, meta, compiled)
    assert cache.launch(_scale_tuned, (1,), args, meta) and compiled.launches[0][1][5:] == (128, "a")


def test_it_finds_the_key_the_installed_autotuner_files_its_pick_under(monkeypatch, cache):
    """The real Autotuner.run, its timing and its launch stubbed (no GPU): remember() finds its pick under the key
    it computes, so that the cache's hits are checked against the autotuner's own state."""
    compiled = FakeCompiled()
    timings = {64: 2.0, 128: 1.0}
    monkeypatch.setattr(_scale_tuned, "_bench", lambda *args, config, **kwargs: timings[config.kwargs["BLOCK"]])
    monkeypatch.setattr(_scale_tuned.fn, "run", lambda *args, **kwargs: compiled)
    args, meta = scale_args(), {"MODE": "a"}
    assert not cache.launch(_scale_tuned, (1,), args, meta)
    cache.remember(_scale_tuned, args, meta, _scale_tuned.run(*args, grid=(1,), warmup=False, **meta))
    assert _scale_tuned.best_config.kwargs["BLOCK"] == 128 and len(cache) == 1
    assert cache.launch(_scale_tuned, (1,), args, meta)
