"""Every block shape the Triton autotuner may pick compiles for the GPUs it targets, without a GPU: each kernel of
distancenet_ops/triton/correlation.py, each autotune candidate and each dot precision (float32 as tf32x3 and as
presplit, bfloat16 native) is lowered to a cubin for sm_90 (for sm_80: every candidate of the default kernels and
modes, the first of the others) with the specialisation the JIT gives FlowNetC's channels-last tensors at batch 36,
and its shared memory must fit the architecture's per-block limit.
presplit's split kernel must compile to 16-byte loads and stores. FP fusion on or off (Triton 3.10 turns its default
off) must give the same machine code.

The autotuner skips a candidate that runs out of resources, but any other compile error would fail every call of
the backend on that GPU; the interpreter tests (tests/test_correlation_triton.py) check the values, this checks the
lowering. Needs only triton (its bundled ptxas).
"""

import re
import subprocess
import tempfile

import pytest

triton = pytest.importorskip("triton")
triton_correlation = pytest.importorskip("distancenet_ops.triton.correlation")
import triton.language as tl  # noqa: E402
from triton.backends.compiler import GPUTarget  # noqa: E402
from triton.compiler import ASTSource  # noqa: E402

from test_correlation_triton import python_function  # noqa: E402

# dynamic shared memory a block may opt into (cudaDevAttrMaxSharedMemoryPerBlockOptin)
SHARED_LIMIT = {90: 227 * 1024, 80: 163 * 1024}
GEOMETRY = dict(KSIZE=1, DISP=20, S1=1, S2=2, PAD=20, R=10, D=21)  # FlowNetC
# FlowNetC at batch 36: C=256, 32x96, 441 output channels; inputs and grad_output channels-last, outputs NCHW
SIZES = dict(C=256, H=32, W=96, Ho=32, Wo=96)
INPUT_STRIDES = (256 * 32 * 96, 1, 96 * 256, 256)
OUTPUT_STRIDES = (441 * 32 * 96, 32 * 96, 96, 1)
GRAD_OUTPUT_STRIDES = (441 * 32 * 96, 1, 96 * 441, 441)
GRAD_STRIDES = (256 * 32 * 96, 32 * 96, 96, 1)
KERNELS = {"forward": triton_correlation._correlation_forward_kernel,
           "rows": triton_correlation._correlation_forward_rows_kernel,
           "flat": triton_correlation._correlation_forward_flat_kernel,
           "window": triton_correlation._correlation_forward_window_kernel,
           "grad1": triton_correlation._correlation_grad1_kernel,
           "grad2": triton_correlation._correlation_grad2_kernel}
CANDIDATES = {"forward": triton_correlation.GPU_FORWARD_CANDIDATES,
              "rows": triton_correlation.GPU_ROW_CANDIDATES,
              "flat": triton_correlation.GPU_FLAT_CANDIDATES,
              "window": triton_correlation.GPU_WINDOW_CANDIDATES,
              "grad1": triton_correlation.GPU_BACKWARD_CANDIDATES,
              "grad2": triton_correlation.GPU_BACKWARD_CANDIDATES}
MODES = {"float32-tf32x3": ("fp32", "tf32x3"), "float32-presplit": ("fp32", "presplit"),
         "bfloat16": ("bf16", "native")}


def kernel_arguments(name):
    """(pointer names, runtime scalars by name, constexprs beyond the geometry) of one kernel at the shapes above."""
    if name in ("forward", "rows", "flat", "window"):
        return (["f1_ptr", "f2_ptr", "f1lo_ptr", "f2lo_ptr", "out_ptr"],
                dict(SIZES, **named("s1", INPUT_STRIDES), **named("s2", INPUT_STRIDES), **named("so", OUTPUT_STRIDES)),
                dict(G=2) if name == "window" else dict(G=2, HSTEP=1))
    other = "f2" if name == "grad1" else "f1"
    stride_name = "s2" if name == "grad1" else "s1"
    return (["go_ptr", f"{other}_ptr", f"{other}lo_ptr", f"g{name[-1]}_ptr"],
            dict(SIZES, **named("sg", GRAD_OUTPUT_STRIDES), **named(stride_name, INPUT_STRIDES),
                 **named("sx", GRAD_STRIDES)), {})


def tma_arguments():
    """The TMA forward's arguments: no input strides (its descriptors view dense channels-last inputs), the batch."""
    return (["f1_ptr", "f2_ptr", "f1lo_ptr", "f2lo_ptr", "out_ptr"], dict(SIZES, B=36, **named("so", OUTPUT_STRIDES)),
            dict(G=2, HSTEP=1, STORE=1))


def named(prefix, strides):
    return {f"{prefix}{axis}": s for axis, s in zip("bchw", strides)}


def compile_kernel(name, config, mode, arch, enable_fp_fusion=True):
    kernel = (triton_correlation._correlation_forward_tma_kernel if name == "tma" else KERNELS[name]).fn
    element, precision = MODES[mode]
    pointers, scalars, extra_constants = tma_arguments() if name == "tma" else kernel_arguments(name)
    constants = dict(GEOMETRY, PRECISION=precision, **extra_constants, **config.kwargs)
    not_specialised = set(triton_correlation._SIZE_ARGS) | {"B"}
    signature, constexprs, attrs = {}, {}, {}
    for index, arg in enumerate(kernel.arg_names):
        if arg in pointers:
            signature[arg] = f"*{element}"
            attrs[(index,)] = [["tt.divisibility", 16]]  # torch's allocations are 16-byte aligned
        elif arg == "scale":
            signature[arg] = "fp32"
        elif arg in constants:
            signature[arg], constexprs[(index,)] = "constexpr", constants[arg]
        else:  # an int: the JIT makes 1 a constant and marks multiples of 16, except where told not to
            value = scalars[arg]
            if value == 1 and arg not in not_specialised:
                signature[arg], constexprs[(index,)] = "constexpr", 1
            else:
                signature[arg] = "i32"
                if value % 16 == 0 and arg not in not_specialised:
                    attrs[(index,)] = [["tt.divisibility", 16]]
    missing = set(kernel.arg_names) - set(signature)
    assert not missing, f"arguments the test does not know: {missing}"
    return lower(ASTSource(kernel, signature, constexprs, attrs), arch, enable_fp_fusion, num_warps=config.num_warps,
                 num_stages=config.num_stages, **({"maxnreg": config.maxnreg} if config.maxnreg else {}))


def lower(source, arch, enable_fp_fusion=True, **options):
    """The compiled kernel of `source` for sm_`arch` (warps of 32), as the JIT would launch it there (FP fusion on:
    Triton's default before 3.10; test_fp_fusion_does_not_change_the_machine_code shows it makes no difference)."""
    return triton.compile(source, target=GPUTarget("cuda", arch, 32),
                          options=dict(options, enable_fp_fusion=enable_fp_fusion))


# the kernels and float32 mode the op runs unless told otherwise (FORWARD_MODE "flat", F32_MODE "tf32x3")
DEFAULT_KERNELS = ("flat", "grad1", "grad2")
DEFAULT_MODES = ("float32-tf32x3", "bfloat16")


def cases():
    """Every candidate of every kernel in every mode for sm_90; for sm_80, every candidate where the op runs by
    default and the first (what DISTANCENET_OPS_TRITON_AUTOTUNE=0 runs) of the opt-in kernels and modes: an opt-in
    lowering for sm_80 is then checked once, not once a block shape, which keeps CI's cold-cache compiles down."""
    for arch in (90, 80):
        for name, candidates in CANDIDATES.items():
            for index in range(len(candidates)):
                for mode in MODES:
                    if arch == 90 or index == 0 or (name in DEFAULT_KERNELS and mode in DEFAULT_MODES):
                        yield pytest.param(name, index, mode, arch, id=f"{name}-{index}-{mode}-{arch}")


@pytest.mark.parametrize("name,index,mode,arch", list(cases()))
def test_candidate_compiles_within_shared_memory(name, index, mode, arch):
    candidates = CANDIDATES[name]
    compiled = compile_kernel(name, candidates[index], mode, arch)
    assert compiled.asm.get("cubin"), "no cubin"
    # more than the limit is what the autotuner skips at launch on that GPU; every candidate must fit the H100 in the
    # default modes (presplit's doubled tiles may not: the tuner then keeps another), and the first (the one tests
    # and DISTANCENET_OPS_TRITON_AUTOTUNE=0 use) every architecture in every mode
    if (arch == 90 and mode != "float32-presplit") or index == 0:
        assert compiled.metadata.shared <= SHARED_LIMIT[arch]
    # the input tiles go through the software pipeline as asynchronous copies (they did not for 16-bit inputs while
    # C was a runtime unknown); only the backward's band of grad_out may stay a plain gather (its 2-byte elements
    # are below cp.async's 4)
    ttgir = compiled.asm["ttgir"]
    assert "async_copy_global_to_local" in ttgir
    assert ttgir.count("tt.load") <= (0 if name in ("forward", "rows", "flat", "window") else 1)
    print(f"{name} {candidates[index]} {mode} sm_{arch}: {compiled.metadata.shared} bytes of shared memory")


@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("index", range(len(triton_correlation.GPU_TMA_CANDIDATES)))
def test_tma_candidate_compiles_to_tensor_memory_copies(index, mode):
    """Each block shape of the TMA forward compiles for sm_90 within its shared memory, its operand tiles copied
    by the TMA in the software pipeline (no cp.async, no gather), and with one row q a GEMM (BLOCK_P = 1) both
    16-bit operands go from shared memory to the tensor cores (no register round trip)."""
    config = triton_correlation.GPU_TMA_CANDIDATES[index]
    compiled = compile_kernel("tma", config, mode, 90)
    assert compiled.asm.get("cubin"), "no cubin"
    if mode != "float32-presplit":
        assert compiled.metadata.shared <= SHARED_LIMIT[90]
    ttgir = compiled.asm["ttgir"]
    assert "async_tma_copy_global_to_local" in ttgir
    assert "async_copy_global_to_local" not in ttgir.replace("async_tma_copy_global_to_local", "")
    assert "tt.load" not in ttgir
    if mode == "bfloat16" and config.kwargs["BLOCK_P"] == 1:
        assert "ttg.local_load" not in ttgir
    print(f"tma {config} {mode} sm_90: {compiled.metadata.shared} bytes of shared memory")


@pytest.mark.parametrize("arch", [90, 80])
def test_presplit_split_kernel_compiles_to_16_byte_accesses(arch):
    # presplit's one pass over each input is bandwidth-bound: it must read x and write both parts 16 bytes at a time
    compiled = lower(split_kernel_source(), arch, num_warps=4)
    ptx = compiled.asm["ptx"]
    assert "ld.global.v4" in ptx and ptx.count("st.global.v4") >= 2
    assert "ld.global.b32 " not in ptx and "st.global.b32 " not in ptx


@pytest.mark.parametrize("pair", [False, True], ids=["single", "pair"])
@pytest.mark.parametrize("element", ["fp32", "bf16"])
@pytest.mark.parametrize("arch", [90, 80])
def test_channels_last_copy_compiles_to_16_byte_accesses_through_shared_memory(arch, element, pair):
    # the NCHW -> channels-last copy of FlowNetC's inputs (C = 256, 32 x 96 pixels) is bandwidth-bound: loads along
    # pixels and stores along channels 16 bytes at a time, the transpose between them in shared memory
    pointers = ["x_ptr", "y_ptr", "x2_ptr", "y2_ptr"] if pair else ["x_ptr", "y_ptr"]
    kernel = (triton_correlation._correlation_channels_last_pair_kernel if pair
              else triton_correlation._correlation_channels_last_kernel)
    signature = dict({name: f"*{element}" for name in pointers}, C="i32", HW="i32", BLOCK_C="constexpr",
                     BLOCK_P="constexpr")
    n = len(pointers)
    attrs = {(index,): [["tt.divisibility", 16]] for index in range(n + 2)}  # aligned pointers; 256 and 3072
    block = triton_correlation._TRANSPOSE_BLOCK
    compiled = lower(ASTSource(kernel, signature, {(n + 2,): block, (n + 3,): block}, attrs), arch, num_warps=4)
    ptx = compiled.asm["ptx"]
    assert "ld.global.v4" in ptx and "st.global.v4" in ptx
    assert compiled.metadata.shared > 0


class StandInHopper:
    """The active driver Inductor asks for a target when it turns a user kernel into TTIR; no GPU needed."""

    def get_current_target(self):
        return GPUTarget("cuda", 90, 32)

    def get_current_device(self):
        return 0


def written_parameters(kernel, arguments):
    """The parameters of `kernel` that torch.compile takes the launch to write: Inductor's own analysis, which
    walks the kernel's TTIR back from each store (an autotuned kernel with its first candidate's block shape)."""
    from torch._higher_order_ops import triton_kernel_wrap
    if hasattr(triton_kernel_wrap, "identify_accessed_tensors"):  # torch 2.13 and later
        return {access.name for access in triton_kernel_wrap.identify_accessed_tensors(
            kernel, arguments, {}).read_writes.writes}
    return set(triton_kernel_wrap.identify_mutated_tensors(kernel, arguments, {}))


def test_torch_compile_sees_both_destinations_of_the_pair_copy_as_written(monkeypatch):
    # The pair copy kernel picks its second source and destination by the grid's axis 1 (one launch for both
    # inputs). Under torch.compile, Inductor finds the tensors a user kernel writes by walking its TTIR back from
    # each store; had it missed y2 behind the branch, functionalization would treat the second copy's buffer as
    # untouched.
    import torch
    from triton.runtime.driver import driver
    monkeypatch.setattr(driver, "_active", StandInHopper())  # (reset_active would look for a GPU driver)
    tensors = {name: torch.empty(2, 16, 4, 4) for name in ("x_ptr", "y_ptr", "x2_ptr", "y2_ptr")}
    sizes = dict(C=16, HW=16, BLOCK_C=64, BLOCK_P=64)
    assert written_parameters(triton_correlation._correlation_channels_last_pair_kernel,
                              dict(tensors, **sizes)) == {"y_ptr", "y2_ptr"}
    single = {name: tensors[name] for name in ("x_ptr", "y_ptr")}
    assert written_parameters(triton_correlation._correlation_channels_last_kernel,
                              dict(single, **sizes)) == {"y_ptr"}


@pytest.mark.parametrize("layout", triton_correlation.LAYOUTS)
@pytest.mark.parametrize("f32_mode", triton_correlation.F32_MODES)
@pytest.mark.parametrize("same_input", [False, True], ids=["two-inputs", "one-input-twice"])
def test_no_launch_passes_a_buffer_it_writes_to_another_parameter(monkeypatch, layout, f32_mode, same_input):
    # Under torch.compile, functionalization gives each argument a kernel writes a buffer of its own and copies them
    # back one after another: a buffer passed to a second parameter comes back with that parameter's copy, which
    # the kernel may never have written. fc17c84 passed the single copy's destination twice to the pair copy kernel
    # and was wrong under torch.compile and opcheck on the H200 (v65) while every eager test passed. Every launch
    # of the op's forward and backward goes through the recorder below instead of the GPU; the op's Python runs on
    # CPU tensors, whose storages tell which arguments share memory.
    import torch
    from triton.runtime.driver import driver
    monkeypatch.setattr(driver, "_active", StandInHopper())  # (reset_active would look for a GPU driver)
    monkeypatch.setattr(triton_correlation, "LAYOUT", layout)
    monkeypatch.setattr(triton_correlation, "TRANSPOSE", "tiled")
    monkeypatch.setattr(triton_correlation, "F32_MODE", f32_mode)
    monkeypatch.setattr(triton_correlation, "COMPILE_THREADS", 1)  # no candidate compiles ahead
    monkeypatch.setattr(triton_correlation, "_check_supported", lambda *inputs: None)  # CPU tensors, no interpreter
    monkeypatch.setattr(triton_correlation, "_launches", lambda tensor: True)
    launches, aliased = [], []

    class Recording:  # stands in for wrap_triton(kernel): kernel[grid](*args) checks the launch, runs nothing
        def __init__(self, kernel):
            self.kernel = kernel
            self.function = python_function(kernel)

        def __getitem__(self, grid):
            return self.launch

        def launch(self, *args, **kwargs):
            code = self.function.__code__
            arguments = dict(zip(code.co_varnames[:code.co_argcount], args), **kwargs)
            name = self.function.__name__
            launches.append(name)
            written = written_parameters(self.kernel, arguments)
            assert written, f"{name}: the analysis found no store (it should find the output)"
            tensors = {key: value for key, value in arguments.items() if isinstance(value, torch.Tensor)}
            for key in written:
                storage = tensors[key].untyped_storage().data_ptr()
                shared = [other for other, value in tensors.items()
                          if other != key and value.untyped_storage().data_ptr() == storage]
                if shared:
                    aliased.append(f"{name}: {key} written, the same buffer as {shared}")

    monkeypatch.setattr(triton_correlation, "wrap_triton", Recording)
    input1, input2 = (torch.randn(1, 8, 6, 7) for _ in range(2))
    if same_input:
        input2 = input1
    grad_output = torch.randn(1, 25, 6, 7)
    triton_correlation.correlation_triton(input1, input2, 1, 2, 1, 1, 2)
    triton_correlation.correlation_triton_backward(grad_output, input1, input2, 1, 2, 1, 1, 2)
    assert len(launches) >= 3  # at least the forward kernel and the two gradient kernels
    assert not aliased, aliased


def split_kernel_source():
    kernel = triton_correlation._split_kernel  # a plain JIT function (the correlation kernels are autotuned)
    signature = {"x_ptr": "*fp32", "high_ptr": "*fp32", "low_ptr": "*fp32", "n": "i32", "BLOCK": "constexpr"}
    attrs = {(index,): [["tt.divisibility", 16]] for index in range(4)}  # aligned pointers, n = 36*256*32*96
    return ASTSource(kernel, signature, {(4,): triton_correlation._SPLIT_BLOCK}, attrs)


def sass(compiled):
    """The instructions of a compiled kernel's cubin, without addresses and encodings (cuobjdump from Triton's
    wheel); the cubins themselves differ in metadata even where the code is the same."""
    try:
        cuobjdump = triton.knobs.nvidia.cuobjdump.path  # Triton >= 3.4
    except AttributeError:
        pytest.skip("this Triton does not say where its bundled cuobjdump is")
    with tempfile.NamedTemporaryFile(suffix=".cubin") as cubin:
        cubin.write(compiled.asm["cubin"])
        cubin.flush()
        listing = subprocess.run([cuobjdump, "-sass", cubin.name], capture_output=True, text=True, check=True).stdout
    return [re.sub(r"/\*[0-9a-f]{4,}\*/|/\* 0x[0-9a-f]+ \*/", "", line).strip()
            for line in listing.splitlines() if line.strip().startswith("/*") and ";" in line]


@pytest.mark.parametrize("name,mode", [(name, mode) for name in KERNELS for mode in MODES] + [("split", None)])
def test_fp_fusion_does_not_change_the_machine_code(name, mode):
    # Triton 3.9 warns that its FP-fusion default (on) turns off in 3.10. The kernels have no separate multiply and
    # add that ptxas could contract (the products are tensor-core dots; the TF32 split is integer bit operations and
    # one subtraction; the scale is a lone multiply), so both settings must give the same sm_90 code: the default's
    # change cannot alter a result or a timing. (The PTX differs: mul.rn.f32 instead of mul.f32.)
    def machine_code(enable_fp_fusion):
        if name == "split":
            return sass(lower(split_kernel_source(), 90, enable_fp_fusion, num_warps=4))
        config = CANDIDATES[name][0]
        return sass(compile_kernel(name, config, mode, 90, enable_fp_fusion))

    fused, unfused = machine_code(True), machine_code(False)
    assert len(fused) > 20, "no instructions read from the cubin"
    assert fused == unfused


@triton.jit
def _multiply_add(x_ptr, y_ptr, z_ptr, out_ptr, BLOCK: tl.constexpr):
    offsets = tl.arange(0, BLOCK)
    x = tl.load(x_ptr + offsets)
    y = tl.load(y_ptr + offsets)
    z = tl.load(z_ptr + offsets)
    tl.store(out_ptr + offsets, x * y + z)


def test_fp_fusion_comparison_sees_a_contraction():
    # the control for the test above: a separate multiply and add is one FFMA with fusion on, FMUL + FADD without
    signature = {"x_ptr": "*fp32", "y_ptr": "*fp32", "z_ptr": "*fp32", "out_ptr": "*fp32", "BLOCK": "constexpr"}
    source = ASTSource(_multiply_add, signature, {(4,): 128})
    fused, unfused = (sass(lower(source, 90, fusion, num_warps=4)) for fusion in (True, False))
    assert any("FFMA" in line for line in fused) and not any("FFMA" in line for line in unfused)
    assert fused != unfused


# ---- compiling an autotuned kernel's candidates on several threads before the autotuner times them -------------

class _Sm90WithoutAGpu:
    """What Triton's JIT asks of the active driver on the way to a compile: enough to compile for sm_90 here."""

    def get_current_device(self):
        return 0

    def get_current_stream(self, device=None):
        return 0

    def get_current_target(self):
        return GPUTarget("cuda", 90, 32)


@pytest.fixture
def sm90_jit(monkeypatch):
    """The JIT compiling for sm_90 without a GPU; returns fresh(jit_function), which gives the function compile
    caches of its own for the test (the module's kernels keep theirs)."""
    from collections import defaultdict
    from triton.runtime import driver

    def fresh(jit_function):
        monkeypatch.setattr(jit_function, "device_caches", defaultdict(jit_function.create_binder))
        return jit_function

    # set directly (set_active's undo, reset_active, would start the real driver, which needs a GPU)
    monkeypatch.setattr(driver, "_active", _Sm90WithoutAGpu())
    return fresh


def flownetc_forward_launch(dtype):
    """(args, meta, grid) of the forward kernels at FlowNetC's channels-last inputs, batch 1, on the CPU."""
    import torch
    f1 = torch.zeros(1, 256, 32, 96, dtype=dtype).contiguous(memory_format=torch.channels_last)
    out = torch.zeros(1, 441, 32, 96, dtype=dtype)
    args = (f1, f1, f1, f1, out, 1 / 256, 256, 32, 96, 32, 96, *f1.stride(), *f1.stride(), *out.stride())
    return args, dict(GEOMETRY, G=2, HSTEP=1, PRECISION="native"), lambda meta: (1, 1)


def compiled_count(jit_function):
    return sum(len(kernels) for kernels, *_ in jit_function.device_caches.values())


def test_compile_candidates_compiles_every_candidate_before_the_autotuner(sm90_jit):
    import torch
    kernel = triton_correlation._correlation_forward_kernel
    sm90_jit(kernel.fn)
    args, meta, grid = flownetc_forward_launch(torch.bfloat16)
    triton_correlation.compile_candidates(kernel, grid, args, meta, threads=2)
    assert compiled_count(kernel.fn) == len(kernel.configs) > 1
    kernel.warmup(*args, grid=grid, **meta)  # what the autotuner's launches find: every candidate already there
    assert compiled_count(kernel.fn) == len(kernel.configs)


@triton.jit
def _fill(out_ptr, BLOCK: tl.constexpr):
    tl.store(out_ptr + tl.arange(0, BLOCK), 1.0)


def test_a_candidate_that_does_not_compile_is_left_to_the_autotuner(sm90_jit, recwarn):
    import torch
    # tl.arange wants a power of two: the 3-wide candidate fails to compile, the 128-wide one compiles
    kernel = triton.autotune(configs=[triton.Config({"BLOCK": 128}), triton.Config({"BLOCK": 3})], key=[])(_fill)
    sm90_jit(kernel.fn)
    triton_correlation.compile_candidates(kernel, lambda meta: (1,), (torch.zeros(128),), {}, threads=2)
    assert compiled_count(kernel.fn) == 1
    assert not [w for w in recwarn if "one at a time" in str(w.message)]


def test_a_failure_to_compile_ahead_leaves_the_compiles_to_the_autotuner(sm90_jit, monkeypatch):
    import torch

    def no_async_mode(*args, **kwargs):
        raise AttributeError("module 'triton' has no attribute 'AsyncCompileMode'")  # a Triton before 3.5

    kernel = triton.autotune(configs=[triton.Config({"BLOCK": 64}), triton.Config({"BLOCK": 128})], key=[])(_fill)
    sm90_jit(kernel.fn)
    monkeypatch.setattr(triton, "AsyncCompileMode", no_async_mode)
    with pytest.warns(RuntimeWarning, match="failed .*AttributeError.*the autotuner compiles them one at a time"):
        triton_correlation.compile_candidates(kernel, lambda meta: (1,), (torch.zeros(128),), {}, threads=2)
    assert compiled_count(kernel.fn) == 0


def test_the_eager_launch_compiles_ahead_once_per_tuning_key(monkeypatch):
    import torch
    compiled, launched = [], []
    monkeypatch.setattr(triton_correlation, "compile_candidates", lambda kernel, *rest: compiled.append(kernel))
    monkeypatch.setattr(triton_correlation, "wrap_triton",
                        lambda kernel: {None: lambda *args, **meta: launched.append(kernel)})
    monkeypatch.setattr(triton_correlation, "_compiled_keys", set())
    monkeypatch.setattr(triton_correlation, "COMPILE_THREADS", 4)
    kernel = triton_correlation._correlation_forward_kernel
    args, meta, _ = flownetc_forward_launch(torch.bfloat16)
    for _ in range(2):
        triton_correlation._launch(kernel, None, *args, **meta)
    assert compiled == [kernel] and len(launched) == 2
    wider, _, _ = flownetc_forward_launch(torch.float32)  # another dtype: another tuning key
    triton_correlation._launch(kernel, None, *wider, **meta)
    assert compiled == [kernel, kernel]
    with torch._subclasses.fake_tensor.FakeTensorMode() as mode:  # tracing: wrap_triton only records the launch
        fake = tuple(mode.from_tensor(a) if isinstance(a, torch.Tensor) else a for a in args[:5]) + args[5:]
        monkeypatch.setattr(triton_correlation, "_compiled_keys", set())
        triton_correlation._launch(kernel, None, *fake, **meta)
    assert len(compiled) == 2 and len(launched) == 4
    monkeypatch.setattr(triton_correlation, "COMPILE_THREADS", 1)
    monkeypatch.setattr(triton_correlation, "_compiled_keys", set())
    triton_correlation._launch(kernel, None, *args, **meta)
    assert len(compiled) == 2 and len(launched) == 5


@pytest.mark.parametrize("value", ["0", "two", "-1"])
def test_compile_threads_knob_refuses_what_is_not_a_count(value):
    import os
    import sys
    code = ("import distancenet_ops, distancenet_ops._backends as b; "
            "print(b.get('triton').reason)")
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, DISTANCENET_OPS_TRITON_COMPILE_THREADS=value), check=True).stdout
    assert f"DISTANCENET_OPS_TRITON_COMPILE_THREADS must be a positive integer, got {value!r}" in out


def test_no_kernel_parameter_has_a_default():
    # torch.compile's Triton kernel wrapper (triton_op / wrap_triton) passes a launch's arguments only, and rejects a
    # kernel with a defaulted constexpr that the launch leaves out ("Incorrect number of arguments passed to
    # kernel"): an opt-in `SHEAR: tl.constexpr = False` on the flat forward broke torch.compile of the default
    # path on the H100 (notes v3.16) while every eager test passed
    import inspect
    kernels = dict(KERNELS, channels_last=triton_correlation._correlation_channels_last_kernel,
                   channels_last_pair=triton_correlation._correlation_channels_last_pair_kernel,
                   split=triton_correlation._split_kernel)
    for name, kernel in kernels.items():
        defaulted = [parameter.name for parameter in inspect.signature(python_function(kernel)).parameters.values()
                     if parameter.default is not inspect.Parameter.empty]
        assert not defaulted, f"{name}: parameters with defaults {defaulted}"
