"""Every block shape the Triton autotuner may pick compiles for the GPUs it targets, without a GPU: each kernel of
distancenet_ops/triton/correlation.py, each autotune candidate and each dot precision (float32 as tf32x3 and as
presplit, bfloat16 native) is lowered to a cubin for sm_90 and sm_80 with the specialisation the JIT gives
FlowNetC's channels-last tensors at batch 36, and its shared memory must fit the architecture's per-block limit.
presplit's split kernel must compile to 16-byte loads and stores.

The autotuner skips a candidate that runs out of resources, but any other compile error would fail every call of
the backend on that GPU; the interpreter tests (tests/test_correlation_triton.py) check the values, this checks the
lowering. Needs only triton (its bundled ptxas).
"""

import pytest

triton = pytest.importorskip("triton")
triton_correlation = pytest.importorskip("distancenet_ops.triton.correlation")
from triton.backends.compiler import GPUTarget  # noqa: E402
from triton.compiler import ASTSource  # noqa: E402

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
           "grad1": triton_correlation._correlation_grad1_kernel,
           "grad2": triton_correlation._correlation_grad2_kernel}
CANDIDATES = {"forward": triton_correlation.GPU_FORWARD_CANDIDATES,
              "grad1": triton_correlation.GPU_BACKWARD_CANDIDATES,
              "grad2": triton_correlation.GPU_BACKWARD_CANDIDATES}
MODES = {"float32-tf32x3": ("fp32", "tf32x3"), "float32-presplit": ("fp32", "presplit"),
         "bfloat16": ("bf16", "native")}


def kernel_arguments(name):
    """(pointer names, runtime scalars by name, constexprs beyond the geometry) of one kernel at the shapes above."""
    if name == "forward":
        return (["f1_ptr", "f2_ptr", "f1lo_ptr", "f2lo_ptr", "out_ptr"],
                dict(SIZES, **named("s1", INPUT_STRIDES), **named("s2", INPUT_STRIDES), **named("so", OUTPUT_STRIDES)),
                dict(G=2, HSTEP=1))
    other = "f2" if name == "grad1" else "f1"
    stride_name = "s2" if name == "grad1" else "s1"
    return (["go_ptr", f"{other}_ptr", f"{other}lo_ptr", f"g{name[-1]}_ptr"],
            dict(SIZES, **named("sg", GRAD_OUTPUT_STRIDES), **named(stride_name, INPUT_STRIDES),
                 **named("sx", GRAD_STRIDES)), {})


def named(prefix, strides):
    return {f"{prefix}{axis}": s for axis, s in zip("bchw", strides)}


def compile_kernel(name, config, mode, arch):
    kernel = KERNELS[name].fn
    element, precision = MODES[mode]
    pointers, scalars, extra_constants = kernel_arguments(name)
    constants = dict(GEOMETRY, PRECISION=precision, **extra_constants, **config.kwargs)
    not_specialised = set(triton_correlation._SIZE_ARGS)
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
    return lower(ASTSource(kernel, signature, constexprs, attrs), arch, num_warps=config.num_warps,
                 num_stages=config.num_stages)


def lower(source, arch, **options):
    """The compiled kernel of `source` for sm_`arch` (warps of 32), as the JIT would launch it there."""
    return triton.compile(source, target=GPUTarget("cuda", arch, 32), options=options)


def cases():
    for name, candidates in CANDIDATES.items():
        for index in range(len(candidates)):
            for mode in MODES:
                yield pytest.param(name, index, mode, id=f"{name}-{index}-{mode}")


@pytest.mark.parametrize("arch", [90, 80])
@pytest.mark.parametrize("name,index,mode", list(cases()))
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
    assert ttgir.count("tt.load") <= (0 if name == "forward" else 1)
    print(f"{name} {candidates[index]} {mode} sm_{arch}: {compiled.metadata.shared} bytes of shared memory")


@pytest.mark.parametrize("arch", [90, 80])
def test_presplit_split_kernel_compiles_to_16_byte_accesses(arch):
    # presplit's one pass over each input is bandwidth-bound: it must read x and write both parts 16 bytes at a time
    kernel = triton_correlation._split_kernel  # a plain JIT function (the correlation kernels are autotuned)
    signature = {"x_ptr": "*fp32", "high_ptr": "*fp32", "low_ptr": "*fp32", "n": "i32", "BLOCK": "constexpr"}
    attrs = {(index,): [["tt.divisibility", 16]] for index in range(4)}  # aligned pointers, n = 36*256*32*96
    compiled = lower(ASTSource(kernel, signature, {(4,): triton_correlation._SPLIT_BLOCK}, attrs), arch, num_warps=4)
    ptx = compiled.asm["ptx"]
    assert "ld.global.v4" in ptx and ptx.count("st.global.v4") >= 2
    assert "ld.global.b32 " not in ptx and "st.global.b32 " not in ptx
