// Tensor-core kernels of correlation on channels-last tensors, k = 1, s1 = 1, sm_80+: mma.sync m16n8k16 for
// float16 / bfloat16, 3xTF32 m16n8k8 for float32. Included by correlation.cu inside its anonymous namespace (needs
// Geometry and ceil_div from there).
//
// Forward, for one image b, NY output rows of one row class (y = yb + s2*j) and NP vertical displacements
// (p = p0 + pl): S[x, x'] = sum_c f1[y+e, x+e, c] * f2[y+e+p*s2, x'+e, c] is a GEMM whose result is needed only on
// the band x' = x + o*s2, |o| <= R. Grouping columns by residue class q = x mod s2 ("class units" u, x = x0+q+s2*u)
// turns the band into u' - u in [-R, R], so a 16-unit m-tile meets only 16 + 2R f2 units: NT n-tiles of 8
// (NT = 5 at FlowNetC, 52 % of the products useful instead of 15 % for the full row GEMM).
//  * block: 32 * s2 * MT threads, warp (q, mt) owns m-tile mt of class q for all NY x NP (y, p) pairs, so each A
//    fragment (f1) is loaded once per k-step for NP pairs and each B fragment (f2 row m) serves the pairs
//    (j, m - j): NY + NP - 1 staged f2 rows for NY * NP pairs.
//  * accumulators stay in fp32 registers over all C; the band then goes through shared memory (rounded once) and
//    leaves as contiguous runs along x of one (p, o) output channel.
// Bound: L2 -> SM traffic of the staged rows (~1 staged f2 row per (y, p) pair: ~1.2 GB at FlowNetC, batch 36)
// and ldmatrix issue; the HBM traffic (inputs once, output once) is ~150 MB.
//
// Backward: both gradients are, per input row Y and vertical displacement p, a band matrix times the other input's
// row:
//   grad1[Xu, c] += sum_w G[u, w] * f2[Y + p*s2, Xw, c],  G[u, w] = g[(p, o = w - R - u), Y - e, Xu - e]
//   grad2[Xu, c] += sum_w G[u, w] * f1[Y - p*s2, Xw, c],  G[u, w] = g[(p, o = u - w + R), Y - e - p*s2, Xw - e]
// with Xu = X0 + q + s2*u (the written columns) and Xw = X0 + q + s2*(w - R) (the other input's window), so
// with kk = w - 16*mt and i = u - 16*mt, kk - i lies in [0, 2R]: a 16 x K band (K = 16*KS >= 16 + 2R) per m-tile,
// zeros elsewhere. Rows of the other input outside the image are skipped (block-uniform). Every element is summed
// by one thread in a fixed order: deterministic.
// (The first tensor-core kernels read NCHW and gathered 2-byte elements with per-element index arithmetic into
// shared memory; on an H100 they were latency-bound, slower than FFMA in the bf16 forward. These replaced them.)

// Output rows of one class (NY) and vertical displacements (NP) per forward block: 1 x 3 by default. Against 2 x 3
// (DISTANCENET_OPS_CUDA_FORWARD_TILE=2x3) it halves the accumulators (~60 fp32 registers a thread instead of 120)
// and the stages (42 KB instead of 61 KB at FlowNetC), so two blocks fit per SM where 2 x 3 runs one, at the price
// of 1.5x the staged f2 rows per pair. On the H100 at FlowNetC, batch 36: float32 2.22 vs 2.57 ms, bfloat16 0.94
// vs 1.14 ms (benchmarks/results/correlation_gpu_h100_v31.log).
// DISTANCENET_OPS_CUDA_FORWARD_TILE=2x2 (80 accumulators, 50 KB stages at FlowNetC: still two blocks per SM) stages
// 3 f2 rows for 4 (y, p) pairs instead of 3 for 3, but two f1 rows instead of one, and 21 displacements in tiles of
// 2 leave one empty: at FlowNetC, batch 36, it copies 4.05 GB (float32) from L2 where 1 x 3 copies 4.36 GB, only
// 7 % less (2 x 3: 3.17 GB, 27 % less, but one block per SM; counted from the planner's pixels and blocks).
// Registers (maxnreg; 0: two blocks of kMaxThreads, at most 128): 1 x 3 in float32 spills 64 bytes at 128 (ptxas,
// sm_90; 40 at 168), 2 x 2 needs more; both may take 168, which still fits two blocks of FlowNetC's 192 threads per
// SM (DISTANCENET_OPS_CUDA_FORWARD_TILE=1x3r168 for the one-row tile).
// Stage layout (pitch): 80 bytes a staged pixel (64 of channels, 16 of padding so that the 8 rows one ldmatrix
// phase reads fall on distinct bank groups), or 64 bytes with the 16-byte chunks of each pixel XOR-swizzled by bits
// 1-2 of its row (kSwizzledPitch: the same distinct bank groups, 20 % less shared memory a stage). The swizzle is
// what lets two blocks of 2 x 3 (2 x 49 KB of stages at FlowNetC, 168 registers) or three stages of 1 x 3 (3 x 34
// KB) fit one SM with a second block: DISTANCENET_OPS_CUDA_FORWARD_TILE=2x3r168 / 1x3s3. On the H200 (notes
// v3.7) neither the staged bytes alone (2 x 3 stages 27 % fewer per pair than 1 x 3: 2x3r168w 9 % faster) nor the
// copies in flight (three stages: 2-3 % faster) bound the forward.
constexpr int kPaddedPitch = 80;
constexpr int kSwizzledPitch = 64;
// swap: the mma roles swapped (f2 the A operand; see the kernel), fewer accumulators a pair (16 instead of 20 at
// FlowNetC), which is what 2 x 3 needs to fit 168 registers: DISTANCENET_OPS_CUDA_FORWARD_TILE=2x3r168w, and the
// default tile swapped, 1x3w.
struct ForwardTile {
  int ny, np, maxnreg, stages, pitch;
  bool swap;
  // Spelled out, not "= default": that is C++20, and setup.py builds as C++17 for torch before 2.14.
  constexpr bool operator==(const ForwardTile& other) const {
    return ny == other.ny && np == other.np && maxnreg == other.maxnreg && stages == other.stages &&
           pitch == other.pitch && swap == other.swap;
  }
};
constexpr ForwardTile kForwardTile{1, 3, 0, 2, kPaddedPitch, false};
constexpr ForwardTile kForwardTileRoomy{1, 3, 168, 2, kPaddedPitch, false};
constexpr ForwardTile kForwardTileWide{2, 3, 0, 2, kPaddedPitch, false};
constexpr ForwardTile kForwardTileSquare{2, 2, 168, 2, kPaddedPitch, false};
constexpr ForwardTile kForwardTileWideRoomy{2, 3, 168, 2, kSwizzledPitch, false};
constexpr ForwardTile kForwardTileDeep{1, 3, 0, 3, kSwizzledPitch, false};
constexpr ForwardTile kForwardTileSwapped{1, 3, 0, 2, kPaddedPitch, true};
constexpr ForwardTile kForwardTileWideSwapped{2, 3, 168, 2, kSwizzledPitch, true};
// The one tile instantiated for bands wider than R = 12 (NT = 7) and for the parts of bands past R = 20 (the
// launches of forward_nhwc in correlation.cu): at the 128-register cap of the others NT = 7 spilled 104-132 bytes.
constexpr ForwardTile kForwardTileWideBand = kForwardTileRoomy;

// One element's bits (uint16_t or uint32_t) from a 32-bit shared-memory address.
template <typename Bits>
__device__ __forceinline__ Bits ld_shared_bits(uint32_t address) {
  static_assert(sizeof(Bits) == 2 || sizeof(Bits) == 4, "a 16- or 32-bit element");
  Bits v = 0;
#if defined(__CUDA_ARCH__)
  if constexpr (sizeof(Bits) == 4) asm volatile("ld.shared.u32 %0, [%1];\n" : "=r"(v) : "r"(address) : "memory");
  else asm volatile("ld.shared.u16 %0, [%1];\n" : "=h"(v) : "r"(address) : "memory");
#endif
  return v;
}

__device__ __forceinline__ uint32_t smem_address(const void* p) {
  return static_cast<uint32_t>(__cvta_generic_to_shared(p));
}

// The epilogues' stores: rows of a tile staged in shared memory, each to a contiguous run along x of an NCHW
// tensor. One element a lane took 8 (16-bit) or 4 (float32) loads and stores for every 16 bytes, in three rounds
// of a warp for a 96-column row; in v95's source counters of the bfloat16 forward the stores and their loop held
// ~8 % of the stall samples in the 40 most-sampled instructions alone. Here a lane moves 16-byte chunks where the
// runs allow it (for a whole launch or not at all: `aligned` says whether the tensor, its row pitch and the tile's
// columns are whole chunks), and a warp takes as many rows at once as whole rows fit its lanes (two of bfloat16's
// 96 columns, twelve chunks each), so that fewer of them idle. Every element is still written once, by one lane.
template <typename scalar_t>
struct RunStores {
  static constexpr int kChunk = 16 / int(sizeof(scalar_t));  // elements a 16-byte chunk
  bool chunks;      // 16-byte chunks, else single elements
  int lanes;        // lanes a row: a power of two
  int rows;         // rows a warp takes at once, 32 / lanes
  int row_in_warp;  // which of them this lane's
  int lane_in_row;

  __device__ __forceinline__ RunStores(bool aligned, int n_cols, int lane) : chunks(aligned), lanes(32) {
    const int units = aligned ? (n_cols + kChunk - 1) / kChunk : n_cols;
    while (lanes > 1 && lanes / 2 >= units) lanes /= 2;
    rows = 32 / lanes;
    row_in_warp = lane / lanes;
    lane_in_row = lane % lanes;
  }

  // This lane's part of the row of n elements at src (shared memory) to dst.
  __device__ __forceinline__ void copy(scalar_t* dst, const scalar_t* src, int n) const {
    int col = lane_in_row;
    if (chunks) {
      const int whole = n / kChunk;
      for (int c = lane_in_row; c < whole; c += lanes) {
        reinterpret_cast<uint4*>(dst)[c] = reinterpret_cast<const uint4*>(src)[c];
      }
      col += whole * kChunk;
    }
    for (; col < n; col += lanes) dst[col] = src[col];
  }
};

// Whether a tile's rows of `cols` elements, stored at `pitch` elements a row of `out`, are whole 16-byte chunks
// (RunStores). The first column of a tile is a multiple of cols.
template <typename scalar_t>
__device__ __forceinline__ bool runs_in_chunks(const scalar_t* out, int64_t pitch, int cols) {
  constexpr int64_t kChunk = 16 / int64_t(sizeof(scalar_t));
  return reinterpret_cast<uintptr_t>(out) % 16 == 0 && pitch % kChunk == 0 && cols % kChunk == 0;
}

// x through a volatile move: a value the compiler neither moves nor merges with its other copies. The forward's
// epilogue works out its band's shared-memory addresses from pinned copies of the lane and warp (and both epilogues
// their rows), so that those addresses are computed where they are used, per block. Hoisted out of the block loop,
// ptxas kept them in local memory across the main loop once RunStores came in (sm_90a, bfloat16, the 2x3r168w
// tile: 240 bytes of spills, 12 before, 4 pinned; the default swapped 2 x 3 tile: 28, 20 before, 0 pinned).
__device__ __forceinline__ int pinned(int x) {
  int y;
  asm volatile("mov.b32 %0, %1;" : "=r"(y) : "r"(x));
  return y;
}

__device__ __forceinline__ void ldmatrix_x4_trans(uint32_t (&r)[4], const uint16_t* p) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0, %1, %2, %3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(smem_address(p))
               : "memory");
#endif
}

__device__ __forceinline__ void ldmatrix_x4(uint32_t (&r)[4], const uint16_t* p) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(smem_address(p))
               : "memory");
#endif
}

// D += A * B, A 16x16 row-major (4 regs), B 16x8 col-major (2 regs), D 16x8 fp32.
template <typename scalar_t>
__device__ __forceinline__ void mma_16816(float (&d)[4], const uint32_t (&a)[4], uint32_t b0, uint32_t b1) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  if constexpr (std::is_same_v<scalar_t, at::BFloat16>) {
    asm volatile("mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0, %1, %2, %3}, {%4, %5, %6, %7}, "
                 "{%8, %9}, {%0, %1, %2, %3};\n"
                 : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
                 : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
  } else {
    asm volatile("mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0, %1, %2, %3}, {%4, %5, %6, %7}, "
                 "{%8, %9}, {%0, %1, %2, %3};\n"
                 : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
                 : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
  }
#endif
}

// n-tiles a 16-unit m-tile's band of dh horizontal displacements needs, rounded up to an instantiated count; 0 when
// the band is too wide.
int mma_forward_nt(int64_t dh) {
  const int need = int(ceil_div(15 + dh, 8));
  if (need <= 3) return 3;
  if (need <= 5) return 5;  // R <= 12: every FlowNet / PWC-Net configuration
  // R <= 20, in the one-row tile with room for 168 registers only (plan_forward_mma_nhwc; at 128, the cap of the
  // tile without one, ptxas spilled 104-132 bytes): the FFMA band kernel took 3.40 ms at R = 14, batch 9 in
  // bfloat16 on the H100 (v77), six times the tensor-core backward of the same call
  if (need <= 7) return 7;
  return 0;
}
int mma_forward_nt(const Geometry& g) { return mma_forward_nt(g.D); }
// The most horizontal displacements one launch takes (NT = 7); a wider band runs as launches over equal parts of it.
constexpr int kForwardMaxBand = 41;

// sm_80+: ldmatrix, cp.async and the m16n8k16 / m16n8k8 mma shapes these kernels use.
bool device_has_mma(const at::Tensor& t) {
  const cudaDeviceProp* prop = at::cuda::getDeviceProperties(t.device().index());
  return prop->major >= 8;
}

// The most dynamic shared memory one block of this device may opt into: 227 KB on sm_90, 163 KB on sm_80/87,
// 99 KB on sm_86/89/120. A tiling above it cannot launch (cudaFuncSetAttribute fails), so the planners refuse it
// and the call falls back to the other kernels.
size_t block_smem_limit(const at::Tensor& t) {
  return at::cuda::getDeviceProperties(t.device().index())->sharedMemPerBlockOptin;
}

// k-steps of 16 a band of 16 + 2R window units needs; 0 when too wide for the instantiated ones.
int mma_backward_ks(const Geometry& g) {
  const int64_t need = ceil_div(16 + 2 * int64_t(g.R), 16);
  // KS = 4 (R 17-24) in the 128-channel tiles only (plan_backward_mma_nhwc): the FFMA band kernel took 12.3 ms at
  // R = 20, 8 x 128 x 64 x 96, on the H200 (v80), slower than the torch backend in bfloat16 (9.25 ms)
  return need <= 2 ? 2 : need <= 3 ? 3 : need <= 4 ? 4 : 0;
}

// ---- forward on channels-last inputs: cp.async staging, 16-bit mma or float32 as 3xTF32 ------------------------
// The forward tiling of the header (block: NY rows of one class, NP displacements, warp (q, mt) owns an m-tile) on
// NHWC inputs, so the channels of one pixel are contiguous: a stage is 64 bytes of channels
// (32 of a 16-bit type, 16 floats) of every staged pixel, copied as four 16-byte cp.async chunks straight into
// [row][class][unit][80-byte pitch] (k-contiguous rows: plain ldmatrix, the 8 rows of one phase on distinct bank
// groups), two stages in flight: every thread moves 16 bytes per instruction, and the next stage's copy overlaps
// this stage's mma work.
// In bytes the ldmatrix pattern is the same for both element sizes: A = 16 units x 32 bytes (k16 of 16-bit or k8
// of tf32), B = 8 units x 32 bytes per n-tile. float32 runs three TF32 products per multiply-add (hi*lo + lo*hi +
// hi*hi with hi = tf32(x), lo = tf32(x - hi)), which keeps float32-level error (Tf32Split says how they are split);
// one TF32 product only when the caller allowed TF32 for float32 matmuls (torch.set_float32_matmul_precision("high"
// / "medium")).
constexpr int kNhwcStageBytes = 64;  // channel bytes of one staged pixel per stage
// Stages (ForwardTile::stages): two by default, this stage's mma work overlapping the next stage's copy. (Three
// stages, two copies in flight, timed the same on the H100 with the 2 x 3 tile at one block per SM: float32 2.58
// vs 2.57 ms, bfloat16 1.14 vs 1.14 ms.) The pitch (ForwardTile::pitch) is the bytes of one staged pixel.

// Byte offset of 16-byte chunk `chunk` (0-3) of staged pixel `pix` in a stage of this pitch. Swizzled: chunk ^
// bits 1-2 of pix, so that the 8 consecutive pixels (rows) of one ldmatrix phase, at one chunk, fall on 8 distinct
// 16-byte bank groups (pix * 64 puts even and odd rows 64 bytes apart, the XOR spreads each four rows apart).
template <int PITCH>
__device__ __forceinline__ int staged_chunk_offset(int pix, int chunk) {
  if constexpr (PITCH == kSwizzledPitch) return pix * PITCH + 16 * (chunk ^ ((pix >> 1) & 3));
  return pix * PITCH + 16 * chunk;
}

struct NhwcForwardTiling {
  ForwardTile tile;  // the instantiation to launch
  bool tma;  // stages copied by the tensor copy engine (sm_90; see StageMaps), else by cp.async
  int mt, u1, u2, cols, threads;  // u1, u2 (and so every staged row) are multiples of 8 pixels
  int pixels1, pixels;  // staged pixels of f1 (NY rows), of f1 and f2 together (NY + NP - 1 f2 rows)
  int64_t n_xtiles, n_ptiles, n_ytiles, blocks;
  // the pixel table (with tma: the row table) follows the stages (and the epilogue's band), the stage barriers
  // (tma) the table
  size_t stage_bytes, table_offset, barrier_offset, smem;
  // The horizontal displacements this launch computes: oi = o_first .. o_first + dh - 1 of 0 .. D - 1. All D but
  // where a band wider than kForwardMaxBand runs in parts (forward_nhwc in correlation.cu), whose launches take the
  // PART instantiations: the others read g.D and 0, so that they compile as they did before parts existed (v83: the
  // FlowNetC kernel reading these fields was 4-5 % slower in float32).
  int o_first, dh;
};

// ---- stage copies by the tensor copy engine (TMA, sm_90) -----------------------------------------------------
// One cp.async.bulk.tensor a staged row and class (FlowNetC, 2 x 3: 12 a stage, issued by one thread) instead of
// a cp.async a 16-byte chunk from every thread (16 a thread a stage, 14 instructions each with the pixel table
// lookup and the loop: in the sm_90 SASS of the 2x3r168w tile about half the bfloat16 stage loop's instructions,
// a fifth of float32's), and no pixel table: each row's box is a run of units at stride s2 in x (the map's element
// stride), zero-filled where it leaves the image or the channels. The maps see an NHWC tensor as 4-D (C, W, H, B),
// boxes of (64 bytes of channels, units, 1, 1) with the copy engine's 64-byte swizzle, which is the kSwizzledPitch
// layout (16-byte chunk k of staged pixel p at 16 * (k ^ ((p >> 1) & 3))) when each staged row starts on a
// 512-byte boundary (it does: rows are multiples of 8 pixels of 64 bytes). Completion: an mbarrier per stage
// buffer, armed with the stage's bytes by the issuing thread, waited on by all (no __syncthreads before the mma).
// The maps are CUtensorMap's 128 opaque bytes (cuda.h), held as plain bytes so that the kernels build with any CUDA.
struct alignas(64) TensorMapBytes {
  unsigned long long opaque[16];
};
struct StageMaps {
  TensorMapBytes f1, f2;
};

__device__ __forceinline__ void mbarrier_init(uint32_t bar, uint32_t count) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("mbarrier.init.shared::cta.b64 [%0], %1;\n" ::"r"(bar), "r"(count) : "memory");
  // the copy engine (the async proxy) completes transactions on it: make the initialisation visible to it
  asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
#endif
}

__device__ __forceinline__ void mbarrier_expect_bytes(uint32_t bar, uint32_t bytes) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("mbarrier.arrive.expect_tx.shared::cta.b64 _, [%0], %1;\n" ::"r"(bar), "r"(bytes) : "memory");
#endif
}

__device__ __forceinline__ void mbarrier_wait(uint32_t bar, uint32_t parity) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  uint32_t done = 0;
  do {
    asm volatile(
        "{\n .reg .pred ready;\n mbarrier.try_wait.parity.shared::cta.b64 ready, [%1], %2;\n"
        " selp.u32 %0, 1, 0, ready;\n}\n"
        : "=r"(done)
        : "r"(bar), "r"(parity)
        : "memory");
  } while (!done);
#endif
}

// The stage buffers' completion by the copy engine: an mbarrier a buffer from `base`, and in bit i of `phases` the
// parity buffer i's next completion will have (every thread waits on every buffer, so all keep the same bits).
struct StageBarriers {
  uint32_t base, phases;
  __device__ __forceinline__ explicit StageBarriers(uint32_t first) : base(first), phases(0) {}
  __device__ __forceinline__ uint32_t operator[](int buffer) const { return base + 8 * buffer; }
  // by the block's first thread; a __syncthreads then publishes them
  __device__ __forceinline__ void init(int buffers) const {
    if (threadIdx.x == 0) {
      for (int i = 0; i < buffers; ++i) mbarrier_init(base + 8 * i, 1);
    }
  }
  // until the buffer's copies have landed, visible to this thread
  __device__ __forceinline__ void wait(int buffer) {
    mbarrier_wait(base + 8 * buffer, (phases >> buffer) & 1u);
    phases ^= 1u << buffer;
  }
};

// box (c, x, y, b) of `map` (coordinates may lie outside the tensor: zero-filled) into shared memory at dst
__device__ __forceinline__ void tma_load_4d(uint32_t dst, const TensorMapBytes& map, int c, int x, int y, int b,
                                            uint32_t bar) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile(
      "cp.async.bulk.tensor.4d.shared::cluster.global.mbarrier::complete_tx::bytes [%0], [%1, {%2, %3, %4, %5}], "
      "[%6];\n" ::"r"(dst),
      "l"(reinterpret_cast<uint64_t>(&map)), "r"(c), "r"(x), "r"(y), "r"(b), "r"(bar)
      : "memory");
#endif
}

// orders this thread's ordinary shared-memory accesses before later copy-engine writes to the same bytes
__device__ __forceinline__ void fence_proxy_async_shared() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory");
#endif
}

// smem_dst: a shared-memory address (smem_address), so that a loop can step it with one 32-bit add
__device__ __forceinline__ void cp_async_16(uint32_t smem_dst, const void* src, bool valid) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  // src-size 0 zero-fills the 16 bytes (borders, channel tail) without reading memory
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n"
               :
               : "r"(smem_dst), "l"(src), "r"(valid ? 16 : 0)
               : "memory");
#endif
}

__device__ __forceinline__ void cp_async_16(void* smem_dst, const void* src, bool valid) {
  cp_async_16(smem_address(smem_dst), src, valid);
}

__device__ __forceinline__ void cp_async_commit() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("cp.async.commit_group;\n" ::: "memory");
#endif
}

template <int N>
__device__ __forceinline__ void cp_async_wait() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("cp.async.wait_group %0;\n" ::"n"(N) : "memory");
#endif
}

__device__ __forceinline__ void ldmatrix_x4_bytes(uint32_t (&r)[4], const unsigned char* p) {
  ldmatrix_x4(r, reinterpret_cast<const uint16_t*>(p));
}

__device__ __forceinline__ void ldmatrix_x2_bytes(uint32_t (&r)[2], const unsigned char* p) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("ldmatrix.sync.aligned.m8n8.x2.shared.b16 {%0, %1}, [%2];\n"
               : "=r"(r[0]), "=r"(r[1])
               : "r"(smem_address(p))
               : "memory");
#endif
}

__device__ __forceinline__ uint32_t to_tf32(float x) {
  uint32_t r = 0;
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm("cvt.rna.tf32.f32 %0, %1;\n" : "=r"(r) : "f"(x));
#endif
  return r;
}

// D += A * B, A 16x8 tf32 row-major (4 regs), B 8x8 tf32 col-major (2 regs), D 16x8 fp32.
__device__ __forceinline__ void mma_1688_tf32(float (&d)[4], const uint32_t (&a)[4], uint32_t b0, uint32_t b1) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("mma.sync.aligned.m16n8k8.row.col.f32.tf32.tf32.f32 {%0, %1, %2, %3}, {%4, %5, %6, %7}, "
               "{%8, %9}, {%0, %1, %2, %3};\n"
               : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
#endif
}

// How float32 operands reach the TF32 tensor cores (16-bit types are multiplied as they are):
//  kCvt  three products, hi = cvt.rna.tf32(x) and lo = cvt.rna.tf32(x - hi): DISTANCENET_OPS_CUDA_F32_SPLIT=cvt,
//        the default until the H200 timed kMask. On sm_90 each cvt.rna is three instructions or more (VIADD,
//        FSETP, SEL: it guards Inf and NaN), ~7 an element for hi and lo, most of the float32 forward's non-mma
//        instructions (device_cuda_notes.md).
//  kMask the default: three products, the same hi by integer rounding, hi = (bits(x) + 0x1000) & 0xffffe000
//        (round half away, what cvt.rna gives for finite x), and lo = x - hi, which is exact, truncated to TF32 by the same mask:
//        3 instructions an element (VIADD, LOP3, FADD: ptxas drops the masks of values that only feed the TF32
//        mma, which ignores the low 13 bits). Truncating lo instead of rounding it costs at most 2^-21 |x|
//        against 2^-22 (a numpy emulation of both at C = 256 gives the same rms error against float64; the
//        float32 accumulation dominates). No guard is needed for a NaN: where the rounding carries a NaN's
//        mantissa into the sign, hi comes out as +-0, but lo = NaN - hi is NaN, so the sum stays NaN; an Inf
//        gives NaN as kCvt does. On the H200 at FlowNetC, batch 36: forward 1.77 vs 2.18 ms, backward 5.56 vs
//        6.03 ms (benchmarks/results/correlation_gpu_h200_v35.log).
//  kNone one TF32 product, only where the caller allowed TF32 matmuls.
enum class Tf32Split { kCvt, kMask, kNone };

// One k-step (32 bytes of channels) of one 16x8 tile: 16-bit mma, or float32 as one or three TF32 mmas.
template <typename scalar_t, Tf32Split kSplit>
struct NhwcMma {
  static constexpr bool kFloat = std::is_same_v<scalar_t, float>;
  // An operand fragment (A: 4 registers, B: 2) as loaded (raw bits) and, for float32, split into TF32 hi and lo
  template <int N>
  struct Fragment {
    uint32_t hi[N], lo[N];
  };
  using A = Fragment<4>;
  using B = Fragment<2>;
  // split once per load: a B fragment is reused by every A it meets
  template <int N>
  __device__ __forceinline__ static Fragment<N> split(const uint32_t* raw) {
    Fragment<N> f;
#pragma unroll
    for (int r = 0; r < N; ++r) {
      if constexpr (kFloat && kSplit == Tf32Split::kMask) {
        constexpr uint32_t kTf32Bits = 0xffffe000u;  // sign, exponent and the 10 mantissa bits TF32 keeps
        f.hi[r] = (raw[r] + 0x1000u) & kTf32Bits;
        f.lo[r] = __float_as_uint(__uint_as_float(raw[r]) - __uint_as_float(f.hi[r])) & kTf32Bits;
      } else if constexpr (kFloat) {
        const float x = __uint_as_float(raw[r]);
        f.hi[r] = to_tf32(x);
        f.lo[r] = kSplit == Tf32Split::kNone ? 0u : to_tf32(x - __uint_as_float(f.hi[r]));
      } else {
        f.hi[r] = raw[r];
      }
    }
    return f;
  }
  __device__ __forceinline__ static void mma(float (&d)[4], const A& a, const B& b) {
    if constexpr (kFloat) {
      if constexpr (kSplit != Tf32Split::kNone) {
        mma_1688_tf32(d, a.lo, b.hi[0], b.hi[1]);  // the small terms first
        mma_1688_tf32(d, a.hi, b.lo[0], b.lo[1]);
      }
      mma_1688_tf32(d, a.hi, b.hi[0], b.hi[1]);
    } else {
      mma_16816<scalar_t>(d, a.hi, b.hi[0], b.hi[1]);
    }
  }
};

// Registers: MAXNREG = 0 with at most 3 (y, p) pairs asks for two resident blocks of kMaxThreads (at most 128
// registers a thread); 2 x 3 (120 accumulators) runs one block; MAXNREG caps the registers instead (see ForwardTile).
#if defined(__CUDACC_VER_MAJOR__) && (__CUDACC_VER_MAJOR__ > 12 || (__CUDACC_VER_MAJOR__ == 12 && __CUDACC_VER_MINOR__ >= 4))
#define DISTANCENET_MAXNREG(n) __maxnreg__(n)
#else
#define DISTANCENET_MAXNREG(n)  // older nvcc: the 2 x 2 tile then runs one block per SM, or spills
#endif
template <typename scalar_t, int NT, Tf32Split kSplit, int NY, int NP, int MAXNREG, int STAGES, int PITCH, bool SWAP,
          bool TMA, bool PART>
__global__ void __launch_bounds__(kMaxThreads, MAXNREG == 0 && NY * NP <= 3 ? 2 : 1)
    DISTANCENET_MAXNREG(MAXNREG == 0 ? 255 : MAXNREG)
correlation_forward_mma_nhwc(const scalar_t* __restrict__ f1, const scalar_t* __restrict__ f2,
                             scalar_t* __restrict__ out, Geometry g, NhwcForwardTiling t,
                             const __grid_constant__ StageMaps maps) {
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ >= 900 || (__CUDA_ARCH__ >= 800 && !TMA))
  static_assert(!TMA || PITCH == kSwizzledPitch, "the copy engine writes the 64-byte swizzled stage layout");
  static_assert(NT <= 5 || !SWAP, "the swapped roles hold two m-tiles of window a n-tile: R <= 12");
  static_assert(!PART || (!SWAP && !TMA), "a part of a band runs in the kForwardTileWideBand tile");
  using Mma = NhwcMma<scalar_t, kSplit>;
  constexpr int ROWS2 = NY + NP - 1;
  constexpr int EPC = 16 / sizeof(scalar_t);           // elements per 16-byte chunk
  constexpr int CC = kNhwcStageBytes / sizeof(scalar_t);  // channels per stage
  // (1024: the copy engine's swizzle is a function of the shared-memory address, so the stages must start on a
  // 512-byte boundary; the dynamic shared memory of a kernel with no static shared memory starts the block's window)
  extern __shared__ __align__(1024) unsigned char forward_smem[];
  unsigned char* const smem_bytes = forward_smem;
  scalar_t* os = reinterpret_cast<scalar_t*>(smem_bytes);  // epilogue: [NY][NP][D][cols], after the last stage
  const int s2 = g.s2, e = g.d - g.P;
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  const int q = warp % s2, mt = warp / s2, nwarps = blockDim.x / 32;
  const size_t f2_offset = size_t(t.pixels1) * PITCH;  // f2 rows follow the f1 rows within a stage
  int* pixel_table = reinterpret_cast<int*>(smem_bytes + t.table_offset);
  const int64_t DD = int64_t(g.D) * g.D;
  const int band = PART ? t.dh : g.D, o_first = PART ? t.o_first : 0;  // this launch's horizontal displacements
  const float scale = g.inv_C;
  const int64_t total = g.B * s2 * t.n_ytiles * t.n_ptiles * t.n_xtiles;
  const int n_stages = int((g.C + CC - 1) / CC);
  // ldmatrix lane roles (bytes): A rows = units, lanes 8-15 / 24-31 the second 8 units, lanes 16-31 the second 16
  // bytes; B rows = units of n-tile n (lanes 0-15) or n+1 (16-31), lanes 8-15 / 24-31 the second 16 bytes.
  const int a_unit = (lane & 7) + 8 * ((lane >> 3) & 1), a_byte = 16 * (lane >> 4);
  const int b_unit = (lane & 7) + 8 * (lane >> 4), b_byte = 16 * ((lane >> 3) & 1);
  // TMA: one barrier a stage buffer (the __syncthreads opening the block loop publishes them)
  StageBarriers barriers(smem_address(smem_bytes + t.barrier_offset));
  if constexpr (TMA) {
    if (smem_address(smem_bytes) % 512 != 0) __trap();  // the layout the copy engine writes would not be the mma's
    barriers.init(STAGES);
  }

  for (int64_t bid = blockIdx.x; bid < total; bid += gridDim.x) {
    const auto [b, qy, yt, pt, xt] = class_tile(bid, s2, t.n_ytiles, t.n_ptiles, t.n_xtiles);
    const int x0 = xt * t.cols;
    const int p0 = -g.R + pt * NP;
    const int yb = qy + s2 * yt * NY;
    const int o_lead = g.R - o_first;  // the f2 window starts this many class units left of the pixel

    // the previous block's epilogue wrote and read the band where the copy engine writes next
    if constexpr (TMA) fence_proxy_async_shared();
    __syncthreads();  // the previous block's epilogue has left shared memory and its stages the table
    const int rows1 = NY * s2, rows = rows1 + ROWS2 * s2;  // staged rows (of one class each) of f1, of both
    int4* row_table = reinterpret_cast<int4*>(smem_bytes + t.table_offset);
    if constexpr (TMA) {
      // The staged rows in shared-memory order, f1 rows (j, class) then f2 rows (m, class), each as (byte offset
      // in the stage, x and y of its box, 1 for f2): a stage's copies are then a table lookup and one copy a row.
      for (int row = threadIdx.x; row < rows; row += blockDim.x) {
        const bool second = row >= rows1;
        const int r = second ? row - rows1 : row;  // j (or m) * s2 + class
        row_table[row] = second ? make_int4(int(t.pixels1 + r * t.u2) * PITCH, x0 + e - s2 * o_lead + r % s2,
                                            yb + e + s2 * (p0 + r / s2), 1)
                                : make_int4(r * t.u1 * PITCH, x0 + e + r % s2, yb + s2 * (r / s2) + e, 0);
      }
    } else {
      // The staged pixels in shared-memory order: f1 rows (j, class, unit), then f2 rows (m, class, unit), so
      // pixel `pix` lands at bytes staged_chunk_offset(pix, 0..3) of a stage. Where their channels start in the
      // image, in 16-byte chunks ((y * W + x) * C / EPC, -1 outside the image), is the same for every stage of
      // this block: worked out once here, so that a stage's copy is a table lookup and one address add per
      // 16-byte chunk (the per-chunk index arithmetic, runtime divisions included, was most of this kernel's
      // instructions on the H100).
      for (int pix = threadIdx.x; pix < t.pixels; pix += blockDim.x) {
        int64_t y, x;
        if (pix < t.pixels1) {
          const int row = pix / t.u1, unit = pix % t.u1;  // row = j * s2 + class
          y = yb + int64_t(s2) * (row / s2) + e;
          x = int64_t(x0) + e + row % s2 + int64_t(s2) * unit;
        } else {
          const int row = (pix - t.pixels1) / t.u2, unit = (pix - t.pixels1) % t.u2;  // row = m * s2 + class
          y = yb + e + int64_t(s2) * (p0 + row / s2);
          x = int64_t(x0) + e - int64_t(s2) * o_lead + row % s2 + int64_t(s2) * unit;
        }
        pixel_table[pix] = (y >= 0 && y < g.H && x >= 0 && x < g.W) ? int((y * g.W + x) * (g.C / EPC)) : -1;
      }
    }
    __syncthreads();
    const scalar_t* f1_image = f1 + b * g.H * g.W * g.C;
    const scalar_t* f2_image = f2 + b * g.H * g.W * g.C;

    // Stage s into buffer s % STAGES: 16-byte part `part` (fixed per thread: blockDim is a multiple of 4) of each
    // pixel; one commit group per call, empty past the last stage, so that the wait below counts groups exactly.
    // A thread's pixels are `step` apart, a multiple of 8, so their swizzle is the same and its destination moves
    // by a constant; f1's pixels and f2's get a loop each (pix and dst run on from one into the other).
    // Per chunk that leaves a table load, a clamp, a wide multiply-add and the copy: the loop with a 64-bit
    // multiply, a pointer select and the swizzle per chunk was ~34 instructions, ~40 % of the float32 forward's
    // (2x3r168w at FlowNetC, sm_90 SASS; ~16 chunks a thread a stage).
    const int part = threadIdx.x & 3, step = blockDim.x >> 2;
    const uint32_t dst_first = smem_address(smem_bytes) + staged_chunk_offset<PITCH>(threadIdx.x >> 2, part);
    const uint32_t dst_step = uint32_t(step) * PITCH;
    auto issue = [&](int s) {
      if constexpr (TMA) {
        // lane 0 of warp w copies rows w, w + nwarps, ... (FlowNetC, 2 x 3: two each); warp 0 arms the barrier
        // with the whole stage's bytes (copies landing before it only take the byte count below zero: the phase
        // cannot complete before its one arrival)
        if (lane != 0 || s >= n_stages) return;
        const int buffer = s % STAGES;
        const uint32_t bar = barriers[buffer];
        const uint32_t stage = smem_address(smem_bytes) + uint32_t(buffer) * uint32_t(t.stage_bytes);
        if (warp == 0) mbarrier_expect_bytes(bar, uint32_t(t.stage_bytes));
#pragma unroll 1
        for (int row = warp; row < rows; row += nwarps) {
          const int4 r = row_table[row];
          tma_load_4d(stage + uint32_t(r.x), r.w ? maps.f2 : maps.f1, s * CC, r.y, r.z, int(b), bar);
        }
        return;
      }
      if (s >= n_stages) {
        cp_async_commit();
        return;
      }
      const int64_t c = int64_t(s) * CC + part * EPC;
      const bool c_ok = c < g.C;
      // this thread's chunk of the stage's channels at pixel 0 of each image; the table adds the pixel's chunks
      const uint4* f1_chunks = reinterpret_cast<const uint4*>(f1_image + (c_ok ? c : 0));
      const uint4* f2_chunks = reinterpret_cast<const uint4*>(f2_image + (c_ok ? c : 0));
      uint32_t dst = dst_first + uint32_t(s % STAGES) * uint32_t(t.stage_bytes);
      int pix = threadIdx.x >> 2;
      for (; pix < t.pixels1; pix += step, dst += dst_step) {
        const int at = pixel_table[pix];
        cp_async_16(dst, f1_chunks + max(at, 0), c_ok && at >= 0);
      }
      for (; pix < t.pixels; pix += step, dst += dst_step) {
        const int at = pixel_table[pix];
        cp_async_16(dst, f2_chunks + max(at, 0), c_ok && at >= 0);
      }
      cp_async_commit();
    };

    // Swapped roles (SWAP, ForwardTile::swap): f2 is the 16-row A operand and f1 the 8-column B, so each 8-unit
    // n-tile nt of output columns meets only the 8 + 2R window units from its own first one: MT2 m-tiles of 16
    // (2 at FlowNetC's R = 10) per n-tile, 2 * MT2 = 4 accumulator tiles a (y, p) pair instead of NT = 5, and as
    // many mma per k-step (66 % of the products useful instead of 52 %), for two more A loads per f2 row.
    constexpr int MT2 = NT == 3 ? 1 : 2;  // NT = 3 holds R <= 4 (8 + 2R <= 16), NT = 5 R <= 12 (<= 32)
    constexpr int NACC = SWAP ? 2 * MT2 : NT;
    float acc[NY][NP][NACC][4];
#pragma unroll
    for (int j = 0; j < NY; ++j)
#pragma unroll
      for (int pl = 0; pl < NP; ++pl)
#pragma unroll
        for (int n = 0; n < NACC; ++n)
#pragma unroll
          for (int r = 0; r < 4; ++r) acc[j][pl][n][r] = 0.f;

#pragma unroll
    for (int s = 0; s < STAGES - 1; ++s) issue(s);
    for (int s = 0; s < n_stages; ++s) {
      // into the buffer stage s - 1 used (the __syncthreads closing iteration s - 1 saw it consumed)
      issue(s + STAGES - 1);
      if constexpr (TMA) {
        barriers.wait(s % STAGES);  // stage s landed, visible to this thread
      } else {
        cp_async_wait<STAGES - 1>();  // groups 0..s have landed for this thread
        __syncthreads();  // stage s landed for every thread
      }
      const unsigned char* f1s = smem_bytes + size_t(s % STAGES) * t.stage_bytes;
      const unsigned char* f2s = f1s + f2_offset;
#pragma unroll
      for (int ks = 0; ks < kNhwcStageBytes / 32; ++ks) {
        // every staged row starts at a multiple of 8 pixels, so a lane's swizzle depends on its unit alone
        const int a_chunk = staged_chunk_offset<PITCH>(a_unit, 2 * ks + a_byte / 16);
        const int b_chunk = staged_chunk_offset<PITCH>(b_unit, 2 * ks + b_byte / 16);
        if constexpr (SWAP) {
          // B: the f1 row's two n-tiles of output units (lanes 16-31 address the second), split once
          typename Mma::B b1[NY][2];
#pragma unroll
          for (int j = 0; j < NY; ++j) {
            uint32_t bq[4];
            ldmatrix_x4_bytes(bq, f1s + (size_t(j * s2 + q) * t.u1 + 16 * mt) * PITCH + b_chunk);
            b1[j][0] = Mma::template split<2>(bq);
            b1[j][1] = Mma::template split<2>(bq + 2);
          }
#pragma unroll
          for (int m = 0; m < ROWS2; ++m) {
            const unsigned char* ap = f2s + (size_t(m * s2 + q) * t.u2 + 16 * mt) * PITCH + a_chunk;
#pragma unroll
            for (int nt = 0; nt < 2; ++nt)
#pragma unroll
              for (int mi = 0; mi < MT2; ++mi) {
                // A: window units 16*mt + 8*nt + 16*mi.. (a multiple of 8: the lane's swizzle holds)
                uint32_t raw[4];
                ldmatrix_x4_bytes(raw, ap + size_t(8 * nt + 16 * mi) * PITCH);
                const typename Mma::A a2 = Mma::template split<4>(raw);
#pragma unroll
                for (int j = 0; j < NY; ++j) {
                  const int pl = m - j;
                  if (pl < 0 || pl >= NP) continue;
                  Mma::mma(acc[j][pl][nt * MT2 + mi], a2, b1[j][nt]);
                }
              }
          }
        } else {
          typename Mma::A a[NY];
#pragma unroll
          for (int j = 0; j < NY; ++j) {
            uint32_t raw[4];
            ldmatrix_x4_bytes(raw, f1s + (size_t(j * s2 + q) * t.u1 + 16 * mt) * PITCH + a_chunk);
            a[j] = Mma::template split<4>(raw);
          }
#pragma unroll
          for (int m = 0; m < ROWS2; ++m) {
            const unsigned char* bp = f2s + (size_t(m * s2 + q) * t.u2 + 16 * mt) * PITCH + b_chunk;
#pragma unroll
            for (int n = 0; n < NT; n += 2) {
              uint32_t bq[4];
              if (n + 1 < NT) {
                ldmatrix_x4_bytes(bq, bp + size_t(8 * n) * PITCH);
              } else {
                uint32_t b2[2];
                ldmatrix_x2_bytes(b2, bp + size_t(8 * n) * PITCH);  // lanes 0-15's addresses: tile n only
                bq[0] = b2[0];
                bq[1] = b2[1];
                bq[2] = bq[3] = 0;
              }
              const typename Mma::B b_n = Mma::template split<2>(bq), b_n1 = Mma::template split<2>(bq + 2);
#pragma unroll
              for (int j = 0; j < NY; ++j) {
                const int pl = m - j;  // f2 row m pairs output row j with displacement p0 + m - j
                if (pl < 0 || pl >= NP) continue;
                Mma::mma(acc[j][pl][n], a[j], b_n);
                if (n + 1 < NT) Mma::mma(acc[j][pl][n + 1], a[j], b_n1);
              }
            }
          }
        }
      }
      __syncthreads();  // buffer s % STAGES is consumed before stage s + STAGES is copied into it
    }

    // Band to shared memory (rounded once), then contiguous runs along x of one (p, o) output channel per warp.
    // Fragment element r of lane (gq, tq) holds row gq + 8*(r/2), column 2*tq + r%2 of its tile: unit row
    // 16*mt + gq + 8*(r/2) and window unit 16*mt + 8*n + 2*tq + r%2, or, swapped, window unit
    // 16*mt + 8*nt + 16*mi + gq + 8*(r/2) and unit 16*mt + 8*nt + 2*tq + r%2; oi = window unit - unit.
    const int e_lane = pinned(lane), e_warp = pinned(warp);  // (see pinned)
    const int gq = e_lane >> 2, tq = e_lane & 3, e_q = e_warp % s2, e_mt = e_warp / s2;
#pragma unroll
    for (int j = 0; j < NY; ++j)
#pragma unroll
      for (int pl = 0; pl < NP; ++pl)
#pragma unroll
        for (int n = 0; n < NACC; ++n)
#pragma unroll
          for (int r = 0; r < 4; ++r) {
            const int nt = n / MT2, mi = n % MT2;
            const int oi = SWAP ? 16 * mi + gq + 8 * (r >> 1) - 2 * tq - (r & 1)
                                : 8 * n + 2 * tq + (r & 1) - gq - 8 * (r >> 1);
            if (oi < 0 || oi >= band) continue;
            const int col = e_q + s2 * (16 * e_mt + (SWAP ? 8 * nt + 2 * tq + (r & 1) : gq + 8 * (r >> 1)));
            os[((j * NP + pl) * band + oi) * t.cols + col] = static_cast<scalar_t>(acc[j][pl][n][r] * scale);
          }
    __syncthreads();
    // (nested loops: the (j, p, o) of a row without divisions)
    const int n_cols = int(std::min<int64_t>(t.cols, g.Wo - x0));
    const RunStores<scalar_t> stores(runs_in_chunks(out, g.Wo, t.cols), n_cols, e_lane);
    for (int j = 0; j < NY; ++j) {
      const int64_t y = yb + int64_t(s2) * j;
      if (y >= g.Ho) break;
      for (int pl = 0; pl < NP && p0 + pl <= g.R; ++pl) {
        for (int oi = e_warp * stores.rows + stores.row_in_warp; oi < band; oi += nwarps * stores.rows) {
          scalar_t* dst = out + ((b * DD + int64_t(p0 + pl + g.R) * g.D + o_first + oi) * g.Ho + y) * g.Wo + x0;
          stores.copy(dst, os + int64_t((j * NP + pl) * band + oi) * t.cols, n_cols);
        }
      }
    }
  }
#elif defined(__CUDA_ARCH__)
  // built only for pre-sm_80 code yet run on an sm_80+ GPU (JIT from old PTX), or the TMA kernel built below sm_90
  // (the host launches it only where its PTX is sm_90's: tma_compiled): fail loudly, not silently
  __trap();
#endif
}

// The channels-last path copies whole 16-byte chunks: 16-byte aligned data (C a whole number of chunks is
// nhwc_applies's check, made before the channels-last copies).
bool nhwc_chunks_aligned(const at::Tensor& f1, const at::Tensor& f2) {
  return reinterpret_cast<uintptr_t>(f1.const_data_ptr()) % 16 == 0 &&
         reinterpret_cast<uintptr_t>(f2.const_data_ptr()) % 16 == 0;
}

// tma: stage by the copy engine where this tiling allows it (t.tma says whether it does; the layout is the cp.async
// one plus the barriers, so the cp.async kernel can still take a tiling planned with tma). o_first, dh: the part of
// the band this launch computes (dh < 0: all of it).
bool plan_forward_mma_nhwc(const Geometry& g, int NT, ForwardTile tile, size_t element_size, size_t smem_limit,
                           bool tma, NhwcForwardTiling& t, int o_first = 0, int dh = -1) {
  t.o_first = o_first;
  t.dh = dh < 0 ? g.D : dh;
  if (NT == 0 || g.s2 > 8) return false;
  // NT = 7 and the parts are instantiated in one tile only
  if ((NT == 7 || t.dh < g.D) && !(tile == kForwardTileWideBand)) return false;
  const int NY = tile.ny, NP = tile.np;
  t.tile = tile;
  const int64_t class_w = ceil_div(g.Wo, g.s2), class_h = ceil_div(g.Ho, g.s2);
  t.mt = static_cast<int>(std::clamp<int64_t>(ceil_div(class_w, 16), 1, 8 / g.s2));
  t.u1 = 16 * t.mt;
  t.u2 = 16 * (t.mt - 1) + 8 * NT;
  t.cols = g.s2 * t.u1;
  t.threads = 32 * g.s2 * t.mt;
  // the pixel table holds offsets within one image in 16-byte chunks as int (an image below 32 GiB)
  if (g.H * g.W * (g.C * int64_t(element_size) / 16) > INT_MAX) return false;
  t.pixels1 = g.s2 * NY * t.u1;
  t.pixels = t.pixels1 + g.s2 * (NY + NP - 1) * t.u2;
  t.stage_bytes = size_t(t.pixels) * tile.pitch;
  const size_t band = size_t(NY) * NP * t.dh * t.cols * element_size;
  t.table_offset = std::max(tile.stages * t.stage_bytes, (band + 15) / 16 * 16);
  t.barrier_offset = (t.table_offset + sizeof(int) * size_t(t.pixels) + 7) / 8 * 8;
  t.smem = t.barrier_offset;
  if (t.smem > smem_limit) return false;
  t.n_xtiles = ceil_div(g.Wo, t.cols);
  t.n_ptiles = ceil_div(g.D, NP);
  t.n_ytiles = ceil_div(class_h, NY);
  t.blocks = g.B * g.s2 * t.n_ytiles * t.n_ptiles * t.n_xtiles;
  // The copy engine: 64-byte swizzled stages, a box of at most 256 columns (units at stride s2), and every box
  // coordinate an int (the farthest: x0 + e + s2 * units and yb + e + s2 * (p0 + NP + NY) past the image's far
  // edge, each term below kMaxParam * 8)
  const int64_t reach = int64_t(kMaxParam) * 64;
  t.tma = tma && tile.pitch == kSwizzledPitch && g.s2 * int64_t(t.u2) <= 256 && g.s2 * int64_t(t.u1) <= 256 &&
          g.W + reach <= INT_MAX && g.H + reach <= INT_MAX && g.B <= INT_MAX && g.C <= INT_MAX &&
          t.smem + 8 * tile.stages <= smem_limit;
  if (t.tma) t.smem += 8 * tile.stages;  // the barriers
  return true;
}

// ---- host side of the copy-engine stages: tensor maps ---------------------------------------------------------
// cuTensorMapEncodeTiled, from the driver through the runtime (no link against libcuda); nullptr where this CUDA
// or driver has none.
#if defined(CUDA_VERSION) && CUDA_VERSION >= 12000
using EncodeTiledFn = CUresult (*)(CUtensorMap*, CUtensorMapDataType, cuuint32_t, void*, const cuuint64_t*,
                                   const cuuint64_t*, const cuuint32_t*, const cuuint32_t*, CUtensorMapInterleave,
                                   CUtensorMapSwizzle, CUtensorMapL2promotion, CUtensorMapFloatOOBfill);
EncodeTiledFn encode_tiled_fn() {
  static const EncodeTiledFn fn = [] {
    void* entry = nullptr;
    cudaDriverEntryPointQueryResult found = cudaDriverEntryPointSymbolNotFound;
#if CUDART_VERSION >= 12050
    const cudaError_t status =
        cudaGetDriverEntryPointByVersion("cuTensorMapEncodeTiled", &entry, 12000, cudaEnableDefault, &found);
#else
    const cudaError_t status = cudaGetDriverEntryPoint("cuTensorMapEncodeTiled", &entry, cudaEnableDefault, &found);
#endif
    if (status != cudaSuccess || found != cudaDriverEntryPointSuccess) {
      (void)cudaGetLastError();  // not an error of this call: the cp.async stages take it
      entry = nullptr;
    }
    return reinterpret_cast<EncodeTiledFn>(entry);
  }();
  return fn;
}
#endif

bool tensor_maps_available() {
#if defined(CUDA_VERSION) && CUDA_VERSION >= 12000
  return encode_tiled_fn() != nullptr;
#else
  return false;
#endif
}

#if defined(CUDA_VERSION) && CUDA_VERSION >= 12000
// One 4-D map of `data`, elements of `element_size` bytes (their type only for its size: the copy moves bits, and
// elements off the tensor come as zero bits), with dims innermost first and the byte strides of the outer three.
// False where the driver has no encoder or refuses the map (the cp.async stages then take the call).
bool encode_map(const void* data, cuuint64_t element_size, const cuuint64_t (&dims)[4], const cuuint64_t (&strides)[3],
                const cuuint32_t (&box)[4], const cuuint32_t (&element_strides)[4], CUtensorMapSwizzle swizzle,
                TensorMapBytes& map) {
  static_assert(sizeof(CUtensorMap) == sizeof(TensorMapBytes), "CUtensorMap is 128 opaque bytes");
  const EncodeTiledFn encode = encode_tiled_fn();
  if (encode == nullptr) return false;
  CUtensorMap encoded;
  const CUresult status =
      encode(&encoded, element_size == 4 ? CU_TENSOR_MAP_DATA_TYPE_UINT32 : CU_TENSOR_MAP_DATA_TYPE_UINT16, 4,
             const_cast<void*>(data), dims, strides, box, element_strides, CU_TENSOR_MAP_INTERLEAVE_NONE, swizzle,
             CU_TENSOR_MAP_L2_PROMOTION_L2_128B, CU_TENSOR_MAP_FLOAT_OOB_FILL_NONE);
  if (status != CUDA_SUCCESS) return false;
  std::memcpy(&map, &encoded, sizeof(map));
  return true;
}
#endif

// The map of NHWC tensor x (dense, 16-byte aligned, C a whole number of 16-byte chunks: nhwc_applies and
// nhwc_chunks_aligned) whose box is `box_bytes` of channels of `units` pixels s2 apart in one row of one image,
// written in the copy engine's swizzle of that span: 64 bytes (the forward's stages, the kSwizzledPitch layout) or
// 128 (the swapped backward's rows).
bool encode_row_map(const at::Tensor& x, const Geometry& g, int box_bytes, int units, TensorMapBytes& map) {
#if defined(CUDA_VERSION) && CUDA_VERSION >= 12000
  TORCH_INTERNAL_ASSERT(box_bytes == 64 || box_bytes == 128, "a copy-engine box of ", box_bytes, " bytes a pixel");
  const cuuint64_t es = x.element_size();
  // (C, W, H, B), innermost first; byte strides of W, H and B
  const cuuint64_t dims[4] = {cuuint64_t(g.C), cuuint64_t(g.W), cuuint64_t(g.H), cuuint64_t(g.B)};
  const cuuint64_t strides[3] = {g.C * es, g.W * g.C * es, g.H * g.W * g.C * es};
  const cuuint32_t box[4] = {cuuint32_t(box_bytes / es), cuuint32_t(units * g.s2), 1, 1};
  const cuuint32_t element_strides[4] = {1, cuuint32_t(g.s2), 1, 1};
  return encode_map(x.const_data_ptr(), es, dims, strides, box, element_strides,
                    box_bytes == 128 ? CU_TENSOR_MAP_SWIZZLE_128B : CU_TENSOR_MAP_SWIZZLE_64B, map);
#else
  (void)x, (void)g, (void)box_bytes, (void)units, (void)map;
  return false;
#endif
}

// The swapped backward's band boxes from grad_out (see swapped_band_columns): grad as a 4-D map (Wo, Ho, D*D, B)
// of its own strides, which need x contiguous and the others whole 16 bytes (band_rows makes them so); a box of
// `columns` columns of one row and the D displacements of one vertical displacement, unswizzled.
bool encode_band_map(const at::Tensor& grad, const Geometry& g, int64_t columns, TensorMapBytes& map) {
#if defined(CUDA_VERSION) && CUDA_VERSION >= 12000
  if (grad.stride(3) != 1) return false;
  const cuuint64_t es = grad.element_size();
  const cuuint64_t dims[4] = {cuuint64_t(g.Wo), cuuint64_t(g.Ho), cuuint64_t(g.D * g.D), cuuint64_t(g.B)};
  const cuuint64_t strides[3] = {grad.stride(2) * es, grad.stride(1) * es, grad.stride(0) * es};
  const cuuint32_t box[4] = {cuuint32_t(columns), 1, cuuint32_t(g.D), 1};
  const cuuint32_t element_strides[4] = {1, 1, 1, 1};
  return encode_map(grad.const_data_ptr(), es, dims, strides, box, element_strides, CU_TENSOR_MAP_SWIZZLE_NONE, map);
#else
  (void)grad, (void)g, (void)columns, (void)map;
  return false;
#endif
}

// Whether this instantiation of a TMA kernel carries sm_90 code: built from sm_90 PTX (not JIT-compiled from an
// older PTX, in which the copy-engine body is compiled out and the kernel traps).
template <typename Kernel>
bool tma_compiled(Kernel kernel) {
  static const bool compiled = [&] {
    cudaFuncAttributes attributes;
    if (cudaFuncGetAttributes(&attributes, kernel) != cudaSuccess) {
      (void)cudaGetLastError();
      return false;
    }
    return attributes.ptxVersion >= 90 && attributes.binaryVersion >= 90;
  }();
  return compiled;
}

// float32 runs one TF32 product instead of three only where the caller allowed TF32 matmuls: the switch
// torch.matmul obeys, torch.set_float32_matmul_precision("high" / "medium"). 16-bit types have one product anyway.
bool tf32_allowed() {
  return at::globalContext().float32MatmulPrecision() != at::Float32MatmulPrecision::HIGHEST;
}

bool knob_selects(const char* name, const char* default_value, const char* other);  // correlation.cu
at::Tensor channels_last(const at::Tensor& x, cudaStream_t stream);                  // correlation.cu

// The float32 split the kernels run this call (read on every call, so one process can time both).
Tf32Split float32_split() {
  const bool cvt = knob_selects("DISTANCENET_OPS_CUDA_F32_SPLIT", "mask", "cvt");  // checked even when unused
  if (tf32_allowed()) return Tf32Split::kNone;
  return cvt ? Tf32Split::kCvt : Tf32Split::kMask;
}

// Calls launch(split) with this call's split as a compile-time constant (a std::integral_constant): float32_split()
// for float32; kCvt, which they ignore, for the 16-bit types, so that they are instantiated once.
template <typename scalar_t, typename Launch>
void with_float32_split(Launch&& launch) {
  if constexpr (std::is_same_v<scalar_t, float>) {
    const Tf32Split split = float32_split();
    if (split == Tf32Split::kMask) return launch(std::integral_constant<Tf32Split, Tf32Split::kMask>{});
    if (split == Tf32Split::kNone) return launch(std::integral_constant<Tf32Split, Tf32Split::kNone>{});
  }
  launch(std::integral_constant<Tf32Split, Tf32Split::kCvt>{});
}

template <typename Kernel, typename scalar_t>
void launch_forward_kernel(Kernel kernel, const at::Tensor& f1, const at::Tensor& f2, at::Tensor& out,
                           const Geometry& g, const NhwcForwardTiling& t, const StageMaps& maps, cudaStream_t stream) {
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, int(t.smem)));
  kernel<<<grid_for(t.blocks), t.threads, t.smem, stream>>>(f1.const_data_ptr<scalar_t>(),
                                                           f2.const_data_ptr<scalar_t>(),
                                                           out.mutable_data_ptr<scalar_t>(), g, t, maps);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <int NT, int NY, int NP, int MAXNREG, int STAGES, int PITCH, bool SWAP, bool PART, typename scalar_t>
void launch_forward_mma_nhwc(const at::Tensor& f1, const at::Tensor& f2, at::Tensor& out, const Geometry& g,
                             const NhwcForwardTiling& t, cudaStream_t stream) {
  with_float32_split<scalar_t>([&](auto split) {
    constexpr Tf32Split kSplit = decltype(split)::value;
    StageMaps maps{};
    if constexpr (PITCH == kSwizzledPitch && !PART) {
      auto tma_kernel =
          correlation_forward_mma_nhwc<scalar_t, NT, kSplit, NY, NP, MAXNREG, STAGES, PITCH, SWAP, true, false>;
      if (t.tma && tma_compiled(tma_kernel) && encode_row_map(f1, g, kNhwcStageBytes, t.u1, maps.f1) &&
          encode_row_map(f2, g, kNhwcStageBytes, t.u2, maps.f2)) {
        return launch_forward_kernel<decltype(tma_kernel), scalar_t>(tma_kernel, f1, f2, out, g, t, maps, stream);
      }
    }
    auto kernel = correlation_forward_mma_nhwc<scalar_t, NT, kSplit, NY, NP, MAXNREG, STAGES, PITCH, SWAP, false, PART>;
    launch_forward_kernel<decltype(kernel), scalar_t>(kernel, f1, f2, out, g, t, maps, stream);
  });
}

// The instantiation a forward tiling names: NT from the band (or its part: PART), NY x NP from the knob.
template <int NT, bool PART, typename scalar_t>
void launch_forward_mma_nhwc_planned(const at::Tensor& f1, const at::Tensor& f2, at::Tensor& out, const Geometry& g,
                                     const NhwcForwardTiling& t, cudaStream_t stream) {
  // (one letter a tile, g skipped: it names the Geometry)
  constexpr ForwardTile a = kForwardTile, b = kForwardTileRoomy, c = kForwardTileWide, d = kForwardTileSquare,
                        e = kForwardTileWideRoomy, f = kForwardTileDeep, h = kForwardTileSwapped,
                        i = kForwardTileWideSwapped;
#define DISTANCENET_LAUNCH_TILE(tile)                                                                          \
  launch_forward_mma_nhwc<NT, tile.ny, tile.np, tile.maxnreg, tile.stages, tile.pitch, tile.swap, PART, scalar_t>( \
      f1, f2, out, g, t, stream)
  TORCH_INTERNAL_ASSERT(PART == (t.dh < g.D), "forward launch of displacements ", t.o_first, "+", t.dh, " of ", g.D,
                        " in the wrong instantiation");
  // the staged window the tiling was planned for is the one this NT's kernel reads
  TORCH_INTERNAL_ASSERT(t.u2 == 16 * (t.mt - 1) + 8 * NT, "forward tiling planned for another NT than ", NT);
  if constexpr (NT == 7 || PART) {  // (the one tiling plan_forward_mma_nhwc gives NT = 7 and parts)
    TORCH_INTERNAL_ASSERT(t.tile == kForwardTileWideBand, "forward tile ", t.tile.ny, "x", t.tile.np,
                          " has no instantiation for NT = ", NT, PART ? " in parts" : "");
    DISTANCENET_LAUNCH_TILE(kForwardTileWideBand);
  } else if (t.tile == a) DISTANCENET_LAUNCH_TILE(a);
  else if (t.tile == b) DISTANCENET_LAUNCH_TILE(b);
  else if (t.tile == c) DISTANCENET_LAUNCH_TILE(c);
  else if (t.tile == d) DISTANCENET_LAUNCH_TILE(d);
  else if (t.tile == e) DISTANCENET_LAUNCH_TILE(e);
  else if (t.tile == f) DISTANCENET_LAUNCH_TILE(f);
  else if (t.tile == h) DISTANCENET_LAUNCH_TILE(h);
  else if (t.tile == i) DISTANCENET_LAUNCH_TILE(i);
  else TORCH_INTERNAL_ASSERT(false, "forward tile ", t.tile.ny, "x", t.tile.np, " has no instantiation");
#undef DISTANCENET_LAUNCH_TILE
}

// ---- backward on channels-last tensors --------------------------------------------------------------------------
// The backward of the header (block: NY input rows of one class and CB channels of the gradient; warp (q, mt)
// owns the 16 x CB tiles of m-tile mt for its NY rows; the other input's rows m are walked, each serving the NY
// (row, p) pairs that meet it, with a band A per pair built in shared memory), on NHWC inputs and grad_out:
//  * the other input's row window is copied by 16-byte cp.async chunks into [class][window unit][CB channels],
//    the next row's copy in flight during this row's work; B fragments by ldmatrix.trans for 16-bit, by 32-bit
//    loads for float32 (a pitch of 8 words mod 32: conflict-free);
//  * the band of grad_out is gathered from channels-last grad_out, where the D displacements o of one output pixel
//    are contiguous: consecutive threads read consecutive addresses (in NCHW each o is another plane);
//  * float32 runs 3xTF32 (TF32 alone only on opt-in), 16-bit mma.sync m16n8k16; fp32 accumulators, one rounding.
// Every gradient element is summed by one thread in a fixed order: deterministic.
// Gradient channels (CB) and input rows (NY) per block: 128 x 1 by default. Against 64 x 2
// (DISTANCENET_OPS_CUDA_BACKWARD_CB=64; the same accumulators) each band is filled for half as many channel tiles
// (the band fill is most of the backward's instructions), at the price of staging each row of the other input for
// one (row, p) pair instead of two. On the H100 at FlowNetC, batch 36: float32 5.99 vs 6.97 ms, bfloat16 3.01 vs
// 3.21 ms. (32 x 2, two blocks per SM, was 6.51 / 5.15 ms and is gone.)
constexpr int kNhwcBwdCB = 128;
constexpr int kNhwcBwdNY = 1;
constexpr int kNhwcBwdCBNarrow = 64;
constexpr int kNhwcBwdNYNarrow = 2;
// 256 x 1 (always two channel groups: 16 n-tiles a warp, as 128 x 1 in one), the default where C > 128 and its
// stages fit (16-bit types; float32's would not fit a block's shared memory): the bands of each row are filled once
// at C = 256 instead of twice. H100, FlowNetC, batch 36 (v50): bfloat16 1.638 ms against 128 x 1's 1.876.
constexpr int kNhwcBwdCBWide = 256;
constexpr int kBandBatch = 8;  // grad_out loads in flight per thread while the bands are filled

// Channel groups (NG): the warps of one (class, m-tile) split the block's CB gradient channels NG ways, so that a
// block runs NG times the warps for the same staged rows and bands. One group of 6 warps (FlowNetC) at one block
// per SM, which the float32 backward's 195 KB of stages force, left each scheduler 1.5 warps: the H100 profile of
// 02430d2 (ncu, v44) issued an instruction every 3.4 cycles, most stalls waiting on fixed-latency dependencies
// (the 3xTF32 splits and mma chains), where bfloat16, two blocks per SM, issued 1.77 a cycle. Two groups (12 warps)
// issue 1.87-1.92 a cycle there: float32 backward 3.604 ms against one group's 4.961 (v50, 8908a56). bfloat16 at
// two blocks per SM loses with two groups (2.363 against 1.875 ms): it is not short of warps.
constexpr int kNhwcBwdGroupedThreads = 384;  // the most threads a block of two channel groups takes

struct NhwcBackwardTiling {
  int cb, ny, groups;                           // CB, NY and NG of the instantiation to launch (NY follows CB)
  int k8;                                       // float32: k-steps of 8 window units the band needs (<= 2 * KS)
  int mt, u2, cols, threads, window;            // window: staged columns of the other input, s2 * u2
  int pitch_b, pitch_a;                         // bytes
  int64_t n_xtiles, n_ctiles, n_ytiles, blocks;
  size_t b_bytes, a_offset, a_bytes;            // two B buffers, then the A bands
  size_t table_offset, smem;                    // then the window table
};

__device__ __forceinline__ void ldmatrix_x4_trans_bytes(uint32_t (&r)[4], const unsigned char* p) {
  ldmatrix_x4_trans(r, reinterpret_cast<const uint16_t*>(p));
}

template <typename scalar_t, int KS, bool kGrad2, Tf32Split kSplit, int CB, int NY, int NG>
__global__ void __launch_bounds__(NG == 1 ? kMaxThreads : kNhwcBwdGroupedThreads)
correlation_backward_mma_nhwc(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ other,
                              scalar_t* __restrict__ out, Geometry g, NhwcBackwardTiling t) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  using Mma = NhwcMma<scalar_t, kSplit>;
  constexpr bool kFloat = std::is_same_v<scalar_t, float>;
  constexpr int EPC = 16 / sizeof(scalar_t);
  constexpr int NPW = CB / 8 / NG;  // n-tiles of 8 channels a warp
  static_assert(CB % (16 * NG) == 0, "B fragments are loaded two n-tiles of 8 channels at a time");
  constexpr int KSUB = kFloat ? 2 : 1;  // mma k-steps per 16 window units (k8 for tf32, k16 for 16-bit)
  extern __shared__ __align__(16) unsigned char smem_bytes[];
  // [NY][s2][mt][16][pitch_a]: the band rows of one (row j, class) are its units u = 16*mt + i in order
  unsigned char* as = smem_bytes + t.a_offset;
  int* window_table = reinterpret_cast<int*>(smem_bytes + t.table_offset);  // [window]
  scalar_t* os = reinterpret_cast<scalar_t*>(smem_bytes);        // epilogue [NY][CB][cols], over the B buffers
  const int s2 = g.s2, e = g.d - g.P;
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  // warp (q, mt, cg): class q, m-tile mt, channel group cg (n-tiles n_first ... n_first + NPW - 1)
  const int q = warp % s2, mt = warp / s2 % t.mt, n_first = warp / (s2 * t.mt) * NPW, nwarps = blockDim.x / 32;
  const int a_rows = 16 * t.mt;  // band rows (units) of one (row j, class)
  const int64_t DD = int64_t(g.D) * g.D, plane = g.H * g.W;
  const float scale = g.inv_C;
  const int64_t total = g.B * s2 * t.n_ytiles * t.n_ctiles * t.n_xtiles;
  const int gq = lane >> 2, tq = lane & 3;
  const int a_row = (lane & 7) + 8 * ((lane >> 3) & 1), a_byte = 16 * (lane >> 4);
  // 16-bit B (ldmatrix.trans): rows = window units k, lanes 8-15 / 24-31 the second 8 k, lanes 16-31 n-tile n+1
  const int b_krow = (lane & 7) + 8 * ((lane >> 3) & 1), b_ntile = lane >> 4;

  for (int v = threadIdx.x; v < int(t.a_bytes / 4); v += blockDim.x)
    reinterpret_cast<uint32_t*>(as)[v] = 0u;  // off-band entries stay zero: the band's place is the same always

  for (int64_t bid = blockIdx.x; bid < total; bid += gridDim.x) {
    const auto [b, qy, yt, ct, xt] = class_tile(bid, s2, t.n_ytiles, t.n_ctiles, t.n_xtiles);
    const int X0 = xt * t.cols, c0 = ct * CB, yb = qy + s2 * yt * NY;
    // the other input's rows yb + s2*(m - R) inside the image: one contiguous range of m
    int m_lo = 0, m_hi = NY + 2 * g.R - 1;
    while (m_lo <= m_hi && yb + int64_t(s2) * (m_lo - g.R) < 0) ++m_lo;
    while (m_hi >= m_lo && yb + int64_t(s2) * (m_hi - g.R) >= g.H) --m_hi;

    // The other input's window columns in shared-memory order (class, unit): their image columns, -1 outside the
    // image; the same for every walked row, so a row's copy is a lookup and an address add per 16-byte chunk.
    for (int w = threadIdx.x; w < t.window; w += blockDim.x) {
      const int64_t xw = int64_t(X0) - int64_t(s2) * g.R + w / t.u2 + int64_t(s2) * (w % t.u2);
      window_table[w] = (xw >= 0 && xw < g.W) ? int(xw) : -1;
    }
    __syncthreads();

    // A thread copies the same 16-byte part of every kParts-th window pixel: blockDim.x is a multiple of kParts
    // (plan_backward_mma_nhwc checks it), so the part, its channel and its place in a staged row are the thread's
    // own, and a chunk costs a table lookup, an address and the copy.
    constexpr int kParts = CB / EPC;  // 16-byte chunks per staged pixel
    auto issue = [&](int m, int buffer) {
      const int part = threadIdx.x % kParts, w_step = blockDim.x / kParts;
      const int64_t c_part = c0 + int64_t(part) * EPC;
      const bool part_ok = c_part < g.C;
      unsigned char* dst = smem_bytes + size_t(buffer) * t.b_bytes + part * 16;
      const scalar_t* row_other = other + (b * g.H + yb + int64_t(s2) * (m - g.R)) * g.W * g.C + c_part;
      for (int w = threadIdx.x / kParts; w < t.window; w += w_step) {
        const int xw = window_table[w];
        const bool valid = part_ok && xw >= 0;
        cp_async_16(dst + size_t(w) * t.pitch_b, valid ? row_other + int64_t(xw) * g.C : other, valid);
      }
      cp_async_commit();
    };

    float acc[NY][NPW][4];
#pragma unroll
    for (int j = 0; j < NY; ++j)
#pragma unroll
      for (int n = 0; n < NPW; ++n)
#pragma unroll
        for (int r = 0; r < 4; ++r) acc[j][n][r] = 0.f;

    __syncthreads();  // the previous block's epilogue has left the B buffers
    if (m_lo <= m_hi) issue(m_lo, 0);
    for (int m = m_lo; m <= m_hi; ++m) {
      const int it = m - m_lo;
      if (m < m_hi) issue(m + 1, (it + 1) % 2);
      // The band of pair (j, p) for this row, zero where its output pixel or displacement does not exist.
      // grad1: A[i][kk = i + oi] = g[(p = m - R - j, oi), Y - e, X - e]
      // grad2: A[i][kk = i - oi + 2R] = g[(p = j + R - m, oi), Y - p*s2 - e, X + s2*(R - oi) - e], gathered by
      //        source pixel: column sc = class + s2*us - s2*R of the window relative to X0.
      // A warp takes one source pixel at a time, its lanes the D displacements o (contiguous in channels-last
      // grad_out: one coalesced run); the pixel's (j, class, unit) come from the loop nest, not from divisions.
      // Loads are batched kBandBatch pixels per warp (all issued before the first store), so that many are in
      // flight: a load-store loop would wait out one L2 round trip per element.
      // Everything that depends on the pixel alone (its grad_out address, whether it exists, its band row) is one
      // value for the whole warp, to which the lanes add their displacement's fixed offset, instead of each
      // element's slot from its own (class, unit, o). It saves fewer instructions than estimated (ncu, notes
      // v3.25: 1-7 %), but the backward runs 5 % faster in float32 and bfloat16 (H100 and H200, notes v3.27).
      // With the band rows of (j, class) in unit order, element (us, oi) lands in row u and column kk:
      //   grad1: u = us, kk = u % 16 + oi;   grad2: u = us - 2R + oi, kk = us - 16 * (u / 16)
      // (the m-tile of a grad2 element is that of its row u, and its column counts from the m-tile's first unit).
      const int es = int(sizeof(scalar_t));
      const int n_us = kGrad2 ? 16 * t.mt + 2 * g.R : 16 * t.mt;  // source units per class
      for (int j = 0; j < NY; ++j) {
        const int p = kGrad2 ? j + g.R - m : m - g.R - j;
        const int64_t Y = yb + int64_t(s2) * j;
        const int64_t yg = (kGrad2 ? Y - int64_t(p) * s2 : Y) - e;
        const bool row_ok = p >= -g.R && p <= g.R && Y < g.H && yg >= 0 && yg < g.Ho;
        const scalar_t* grad_row =
            row_ok ? grad + ((b * g.Ho + yg) * g.Wo) * DD + int64_t(p + g.R) * g.D : grad;
        for (int cls = 0; cls < s2; ++cls) {
          unsigned char* band_rows = as + size_t((j * s2 + cls) * a_rows) * t.pitch_a;
          // grad_out column of the class's source unit 0
          const int64_t x_first = int64_t(X0) + cls - (kGrad2 ? int64_t(s2) * g.R : 0) - e;
          for (int us0 = warp; us0 < n_us; us0 += kBandBatch * nwarps) {
            for (int o0 = 0; o0 < g.D; o0 += 32) {
              const int oi = o0 + lane;
              scalar_t vals[kBandBatch];
              int slots[kBandBatch];  // byte offset of the element in the bands, -1 if it lands outside this tile
              const bool lane_ok = oi < g.D;
#pragma unroll
              for (int k = 0; k < kBandBatch; ++k) {
                // the pixel's terms: the same for every lane of the warp
                const int us = us0 + k * nwarps;
                const int64_t xg = x_first + int64_t(s2) * us;
                const bool pixel_ok = row_ok && xg >= 0 && xg < g.Wo;
                const scalar_t* src = grad_row + (pixel_ok ? xg * DD : 0);
                if constexpr (kGrad2) {
                  // The early exit and the guarded load keep each load in a block of its own: as one straight
                  // block (like grad1's), ptxas interleaved grad2's loads with the stores below, one L2 round trip
                  // an element (notes v3.25: 768 -> 941 us in bfloat16 on the H100).
                  const int u = us - 2 * g.R + oi;
                  slots[k] = -1;
                  vals[k] = scalar_t(0.f);
                  if (!lane_ok || us >= n_us || unsigned(u) >= unsigned(a_rows)) continue;
                  if (pixel_ok) vals[k] = src[oi];
                  slots[k] = u * t.pitch_a + (us - (u & ~15)) * es;
                } else {
                  const bool ok = lane_ok && us < n_us;
                  slots[k] = ok ? us * t.pitch_a + ((us & 15) + oi) * es : -1;
                  vals[k] = (ok && pixel_ok) ? src[oi] : scalar_t(0.f);
                }
              }
#pragma unroll
              for (int k = 0; k < kBandBatch; ++k)
                if (slots[k] >= 0) *reinterpret_cast<scalar_t*>(band_rows + slots[k]) = vals[k];
            }
          }
        }
      }
      if (m < m_hi) cp_async_wait<1>(); else cp_async_wait<0>();
      __syncthreads();  // this row's window and bands are in place
      const unsigned char* bs = smem_bytes + size_t(it % 2) * t.b_bytes + (size_t(q) * t.u2 + 16 * mt) * t.pitch_b;
#pragma unroll
      for (int ks = 0; ks < KS; ++ks) {
#pragma unroll
        for (int sub = 0; sub < KSUB; ++sub) {
          // float32: the band of 16 + 2R units needs t.k8 k-steps of 8 (5 of KS = 3's 6 at R = 10); A is zero
          // beyond them
          if (kFloat && 2 * ks + sub >= t.k8) continue;
          const int kbyte = (kFloat ? 32 * (2 * ks + sub) : 32 * ks);  // 32 bytes per mma k-step
          typename Mma::A a[NY];
#pragma unroll
          for (int j = 0; j < NY; ++j) {
            uint32_t raw[4];
            ldmatrix_x4_bytes(raw, as + (size_t((j * s2 + q) * a_rows + 16 * mt + a_row)) * t.pitch_a + kbyte + a_byte);
            a[j] = Mma::template split<4>(raw);
          }
#pragma unroll
          for (int n = 0; n < NPW; n += 2) {
            uint32_t bq[4];
            if constexpr (kFloat) {
              // b0 = (k t, n g), b1 = (k t+4, n g) of n-tiles n and n+1
              const unsigned char* base =
                  bs + size_t(16 * ks + 8 * sub + tq) * t.pitch_b + 4 * (8 * (n_first + n) + gq);
              bq[0] = *reinterpret_cast<const uint32_t*>(base);
              bq[1] = *reinterpret_cast<const uint32_t*>(base + 4 * t.pitch_b);
              bq[2] = *reinterpret_cast<const uint32_t*>(base + 32);
              bq[3] = *reinterpret_cast<const uint32_t*>(base + 4 * t.pitch_b + 32);
            } else {
              ldmatrix_x4_trans_bytes(bq, bs + size_t(16 * ks + b_krow) * t.pitch_b +
                                              size_t(8 * (n_first + n + b_ntile)) * sizeof(scalar_t));
            }
            const typename Mma::B b_n = Mma::template split<2>(bq), b_n1 = Mma::template split<2>(bq + 2);
#pragma unroll
            for (int j = 0; j < NY; ++j) {
              Mma::mma(acc[j][n], a[j], b_n);
              Mma::mma(acc[j][n + 1], a[j], b_n1);
            }
          }
        }
      }
      __syncthreads();  // buffer it % 2 and the bands are consumed
    }

    // Tiles to shared memory (rounded once), then contiguous runs along x of one (channel, row) of the NCHW
    // gradient. Fragment element r of lane (gq, tq): unit row 16*mt + gq + 8*(r/2), channel 8*n + 2*tq + r%2.
#pragma unroll
    for (int j = 0; j < NY; ++j)
#pragma unroll
      for (int n = 0; n < NPW; ++n)
#pragma unroll
        for (int r = 0; r < 4; ++r) {
          const int col = q + s2 * (16 * mt + gq + 8 * (r >> 1));
          os[(j * CB + 8 * (n_first + n) + 2 * tq + (r & 1)) * t.cols + col] =
              static_cast<scalar_t>(acc[j][n][r] * scale);
        }
    __syncthreads();
    for (int row = warp; row < NY * CB; row += nwarps) {
      const int cl = row % CB, j = row / CB;
      const int64_t c = c0 + cl, Y = yb + int64_t(s2) * j;
      if (c >= g.C || Y >= g.H) continue;
      scalar_t* dst = out + (b * g.C + c) * plane + Y * g.W + X0;
      const scalar_t* src = os + int64_t(row) * t.cols;
      const int n_cols = int(std::min<int64_t>(t.cols, g.W - X0));
      for (int col = lane; col < n_cols; col += 32) dst[col] = src[col];
    }
  }
#elif defined(__CUDA_ARCH__)
  __trap();  // see correlation_forward_mma_nhwc
#endif
}

// groups: the channel groups NG (1, or 2 with the 128-channel tile where the block stays within
// kNhwcBwdGroupedThreads).
bool plan_backward_mma_nhwc(const Geometry& g, int KS, int CB, int groups, size_t element_size, size_t smem_limit,
                            NhwcBackwardTiling& t) {
  if (KS == 0 || g.s2 > 8) return false;
  const bool instantiated = (CB == kNhwcBwdCB && (groups == 1 || groups == 2)) ||
                            (CB == kNhwcBwdCBNarrow && groups == 1) || (CB == kNhwcBwdCBWide && groups == 2);
  // launch_backward_mma_nhwc_planned has no kernel for these
  if (!instantiated || (KS == 4 && CB != kNhwcBwdCB)) return false;
  t.cb = CB;
  t.groups = groups;
  const int NY = t.ny = CB == kNhwcBwdCBNarrow ? kNhwcBwdNYNarrow : kNhwcBwdNY;  // the rows paired with CB
  const int64_t class_w = ceil_div(g.W, g.s2), class_h = ceil_div(g.H, g.s2);
  t.mt = static_cast<int>(std::clamp<int64_t>(ceil_div(class_w, 16), 1, 8 / g.s2));
  t.k8 = static_cast<int>(ceil_div(16 + 2 * int64_t(g.R), 8));
  t.u2 = 16 * (t.mt - 1) + 16 * KS;
  t.window = g.s2 * t.u2;
  t.cols = g.s2 * 16 * t.mt;
  t.threads = 32 * g.s2 * t.mt * groups;
  if (t.threads > (groups == 1 ? kMaxThreads : kNhwcBwdGroupedThreads)) return false;
  // the staging gives each thread one 16-byte part of every pixel it copies (CB / EPC parts: at most 64, float32's
  // 256 channels, which always run in two groups of warps)
  if (t.threads % (CB * int(element_size) / 16) != 0) return false;
  // B rows: CB channels + 16 bytes (16-bit: ldmatrix phases on distinct bank groups) or + 32 bytes (float32:
  // 8 words mod 32, so the 32 lanes' (k, n) words fall on distinct banks); A rows: 16*KS units + 16 bytes.
  t.pitch_b = int(CB * element_size + (element_size == 4 ? 32 : 16));
  t.pitch_a = int(16 * KS * element_size + 16);
  t.b_bytes = size_t(g.s2) * t.u2 * t.pitch_b;
  t.a_offset = 2 * t.b_bytes;
  t.a_bytes = size_t(NY) * g.s2 * t.mt * 16 * t.pitch_a;
  const size_t out_bytes = size_t(NY) * CB * t.cols * element_size;
  if (out_bytes > t.a_offset) return false;  // the epilogue tile must fit over the B buffers, not the bands
  t.table_offset = t.a_offset + t.a_bytes;  // a multiple of 16: pitch_a is
  t.smem = t.table_offset + sizeof(int) * size_t(t.window);
  if (t.smem > smem_limit) return false;
  t.n_xtiles = ceil_div(g.W, t.cols);
  t.n_ctiles = ceil_div(g.C, CB);
  t.n_ytiles = ceil_div(class_h, NY);
  t.blocks = g.B * g.s2 * t.n_ytiles * t.n_ctiles * t.n_xtiles;
  return true;
}

// Both gradients of a channels-last backward: kernel1 (grad1, from f2) then kernel2 (grad2, from f1), each with the
// tiling's shared memory, blocks and threads, and `extra` after the tiling (the swapped kernels' tensor maps). The
// band and the swapped kernels launch through it.
template <typename scalar_t, typename Kernel, typename Tiling, typename... Extra>
void launch_gradient_kernels(Kernel kernel1, Kernel kernel2, const at::Tensor& grad, const at::Tensor& f1,
                             const at::Tensor& f2, at::Tensor& grad1, at::Tensor& grad2, const Geometry& g,
                             const Tiling& t, cudaStream_t stream, const Extra&... extra) {
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel1, cudaFuncAttributeMaxDynamicSharedMemorySize, int(t.smem)));
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel2, cudaFuncAttributeMaxDynamicSharedMemorySize, int(t.smem)));
  kernel1<<<grid_for(t.blocks), t.threads, t.smem, stream>>>(grad.const_data_ptr<scalar_t>(),
                                                            f2.const_data_ptr<scalar_t>(),
                                                            grad1.mutable_data_ptr<scalar_t>(), g, t, extra...);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  kernel2<<<grid_for(t.blocks), t.threads, t.smem, stream>>>(grad.const_data_ptr<scalar_t>(),
                                                            f1.const_data_ptr<scalar_t>(),
                                                            grad2.mutable_data_ptr<scalar_t>(), g, t, extra...);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <int KS, int CB, int NY, int NG, typename scalar_t>
void launch_backward_mma_nhwc(const at::Tensor& grad, const at::Tensor& f1, const at::Tensor& f2,
                              at::Tensor& grad1, at::Tensor& grad2, const Geometry& g, const NhwcBackwardTiling& t,
                              cudaStream_t stream) {
  with_float32_split<scalar_t>([&](auto split) {
    constexpr Tf32Split kSplit = decltype(split)::value;
    launch_gradient_kernels<scalar_t>(correlation_backward_mma_nhwc<scalar_t, KS, false, kSplit, CB, NY, NG>,
                                      correlation_backward_mma_nhwc<scalar_t, KS, true, kSplit, CB, NY, NG>, grad,
                                      f1, f2, grad1, grad2, g, t, stream);
  });
}

// The instantiation a backward tiling names: KS from the band, (CB, NY) from the knob, NG from the planner.
template <int KS, typename scalar_t>
void launch_backward_mma_nhwc_planned(const at::Tensor& grad, const at::Tensor& f1, const at::Tensor& f2,
                                      at::Tensor& grad1, at::Tensor& grad2, const Geometry& g,
                                      const NhwcBackwardTiling& t, cudaStream_t stream) {
  // KS = 4 is instantiated in the 128-channel tiles only (plan_backward_mma_nhwc)
  TORCH_INTERNAL_ASSERT(KS != 4 || t.cb == kNhwcBwdCB, "backward tile of ", t.cb, " channels has no KS = ", KS,
                        " instantiation");
  if constexpr (KS != 4) {
    if (t.cb == kNhwcBwdCBWide) {
      return launch_backward_mma_nhwc<KS, kNhwcBwdCBWide, kNhwcBwdNY, 2, scalar_t>(grad, f1, f2, grad1, grad2, g, t,
                                                                                  stream);
    }
    if (t.cb == kNhwcBwdCBNarrow) {
      return launch_backward_mma_nhwc<KS, kNhwcBwdCBNarrow, kNhwcBwdNYNarrow, 1, scalar_t>(grad, f1, f2, grad1,
                                                                                          grad2, g, t, stream);
    }
  }
  if (t.groups == 2) {
    launch_backward_mma_nhwc<KS, kNhwcBwdCB, kNhwcBwdNY, 2, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream);
  } else {
    launch_backward_mma_nhwc<KS, kNhwcBwdCB, kNhwcBwdNY, 1, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream);
  }
}

// ---- backward on channels-last tensors with the mma roles swapped ----------------------------------------------
// The products of correlation_backward_mma_nhwc, transposed: grad^T[c, u] = sum_w other^T[c, w] * G^T[w, u], so
//  * A is the other input's staged row, 16 channels x 16 window units, read by ldmatrix.trans from the same
//    [class][window unit][CB channels] stages (and the same staging: one 16-byte part of every kParts-th pixel a
//    thread);
//  * B is the band, 16 window units x 8 output units (an n-tile). An n-tile's units u meet the window units
//    w - u in [0, 2R] of its own, 8 + 2R of them: KS k-steps of 16 (two at FlowNetC, 21 of 32 units useful, against
//    21 of 48 for a 16-unit m-tile of the band kernel), and 1008 nonzero entries of 1536 (against 2304) a class row.
//  * No band in shared memory: each thread loads its B fragment elements straight from channels-last grad_out into
//    registers (grad1: one output pixel a lane group, its D displacements o of one p contiguous, so the 4 * KS
//    elements sit at fixed offsets of one address; grad2: one element a pixel). Which of them exist is a mask
//    fixed per block, and the loads for the next walked row are in flight during this row's products.
//  * warp (class q, channel group of kSwappedMT m-tiles, n group of NNT n-tiles): 4 x 3 tiles (48 accumulators)
//    or 4 x 2, whichever pads a class row less (FlowNetC's 48 units: 3; FlowNet's 48 x 64 at s2 = 2, 32 units: 2);
//    each A fragment serves the n-tiles whose window it covers, each B fragment 4 m-tiles.
// At FlowNetC (s2 = 2, R = 10, 48 units a class row, 256 channels) a (row, p) pair takes 192 m16n8k16 mmas here
// against 288 (notes v3.30). Every gradient element is summed by one thread in a fixed order, the same for either
// NNT and channel tile: deterministic.
// float32 runs the same tiling as 3xTF32 m16n8k8 (TF32 alone on opt-in, Tf32Split): k-steps of 8 window units, A
// fragments by four 32-bit shared loads (ldmatrix.trans moves 16-bit elements only; a pitch of 8 words mod 32 puts
// the 32 lanes' words on distinct banks), split into TF32 hi and lo once per load, B split once per walked row.
// Two m-tiles a warp (32 channels) and blocks of 64 channels: the split B fragments take 48 registers at NNT = 3,
// and 64 channels keep two blocks' stages (2 x 83 KB at FlowNetC) on one SM.
// Copy engine (TMA, 16-bit on sm_90, the default there; DISTANCENET_OPS_CUDA_BACKWARD_COPY=cp.async turns it off:
// on the H200 at FlowNetC, batch 36, bfloat16 0.671 against 0.919 ms, v97): each walked row's window is s2 x
// CB / 64 boxes of 64 channels (128 bytes) x u2 units s2 apart, issued by one thread and completed on an mbarrier,
// instead of ~9 16-byte cp.async chunks a thread, each ~25 instructions with its table lookup and 64-bit address
// (in the sm_90a SASS of the FlowNetC grad1 kernel, ~225 of a walked row's ~420 instructions a thread, against 24
// HMMA). The boxes land in the copy engine's 128-byte swizzle, [buffer][channel group][class][unit][128 bytes] with
// 16-byte chunk k of row r at 16 * (k ^ (r & 7)): a warp's 64 channels are one group, and every ldmatrix row it
// addresses is its lane's (lane & 7) modulo 8, so a lane's swizzle is fixed and the 8 rows of a phase still meet 8
// bank groups.
constexpr int kSwappedMT = 4;            // channel m-tiles of 16 a warp, 16-bit
constexpr int kSwappedMTFloat = 2;       // float32
constexpr int kSwappedCBFloat = 64;      // float32's channels a block
constexpr int kSwappedMaxThreads = 512;  // at most 128 registers a thread: 4 x 3 x 4 accumulators fit
constexpr int kSwappedBoxBytes = 128;    // TMA: the channels of one box row, a warp's 4 m-tiles of 16-bit
// TMA, the band: each walked row's D displacements of grad_out (NCHW, x contiguous) come by one more box, D rows of
// the columns the block's lanes read (grad1: its output columns; grad2: its window), in place of the channels-last
// copy of grad_out that the global loads need (on the H100 at FlowNetC in bfloat16, an 81 us kernel of the call,
// v91). A lane's B elements are then 2-byte (4-byte) shared loads at (oi, column). The box's rows are
// swapped_band_columns(n) columns for n needed: in 16-bit, 8 modulo 16 columns (16 modulo 32 bytes) put every lane
// of a load on its own bank in grad1 at s2 = 2 and in grad2 at s2 1 and 3, and two lanes a bank elsewhere (grad2 at
// s2 = 2: the fewest any pitch gives there; four in grad2 at s2 = 4), over every first column of a box (SwappedBand)
// and R 2-20 (a count over the lanes' addresses). In float32 (32 modulo 64 bytes) two lanes share a bank at s2 = 2
// in both gradients, the fewest of any pitch of whole 16 bytes, and at most two at odd s2.
constexpr int64_t swapped_band_columns(int64_t needed) {
  return std::min<int64_t>(256, (needed + 7) / 16 * 16 + 8);
}

struct NhwcSwappedTiling {
  int cb, ks, nnt;                     // CB, KS and NNT of the instantiation to launch
  // the window copied by the tensor copy engine, in its 128-byte swizzle, and the band from NCHW grad_out by it too
  bool tma;
  int n_groups, nt, u2, window, cols, threads, pitch;  // nt = n-tiles a class row; pitch: bytes a staged pixel
  int64_t n_xtiles, n_ctiles, n_ytiles, blocks;
  // two stage buffers, then the window table (cp.async, float32) and the two buffers' band boxes (SwappedBand) and
  // barriers (tma)
  size_t b_bytes, table_offset, barrier_offset, smem;
  size_t smem_limit;  // the limit it was planned for (a tma plan the driver refuses is planned again without)
};

// tma: where the band boxes lie in shared memory, one a stage buffer of `bytes` from `offset`; the bytes a row of
// grad1's and of grad2's box (one displacement's columns; see swapped_band_columns); and the columns from each box's
// first to the first its lanes read. A box starts on a 16-byte boundary of grad_out's rows: at any other column
// the copy engine faults (an illegal instruction, seen on an H200 in grad2, whose first column is X0 - e - s2*R).
// Worked out from the tiling by swapped_band, and passed to the kernels with the maps rather than in the tiling: the
// cp.async and float32 kernels read none of it, and with the tiling 24 bytes larger ptxas spilled 32 bytes in
// FlowNetC's float32 kernels.
struct SwappedBand {
  size_t offset, bytes;
  int pitch1, pitch2, shift1, shift2;
};

// The swapped copy-engine backward's maps: both inputs' rows (channels-last, as the forward's StageMaps) and
// grad_out's band boxes (NCHW), one map each kernel since the box width is part of a map: grad1's spans the block's
// output columns, grad2's its window; and the boxes' place in shared memory.
struct SwappedMaps {
  TensorMapBytes f1, f2, band1, band2;
  SwappedBand band;
};

// Element i of a thread's B elements of one n-tile, as a window unit of the n-tile's window less the thread's first
// k (2tq in 16-bit, tq in float32). 16-bit: k-step i / 4 of 16 units, then b0's two k (2tq, 2tq + 1) and b1's (2tq
// + 8, 2tq + 9). float32: k-step i / 2 of 8 units, then b0's k (tq) and b1's (tq + 4).
template <bool kFloat>
__device__ __forceinline__ constexpr int swapped_b_k(int i) {
  return kFloat ? 8 * (i / 2) + 4 * (i & 1) : 16 * (i / 4) + (i & 1) + 8 * ((i >> 1) & 1);
}

template <typename scalar_t, int KS, bool kGrad2, Tf32Split kSplit, int CB, int NNT, bool TMA>
__global__ void __launch_bounds__(kSwappedMaxThreads, 1)
correlation_backward_swapped_nhwc(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ other,
                                  scalar_t* __restrict__ out, Geometry g, NhwcSwappedTiling t,
                                  const __grid_constant__ std::conditional_t<TMA, SwappedMaps, StageMaps> maps) {
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ >= 900 || (__CUDA_ARCH__ >= 800 && !TMA))
  constexpr bool kFloat = std::is_same_v<scalar_t, float>;
  using Mma = NhwcMma<scalar_t, kSplit>;
  using Bits = std::conditional_t<kFloat, uint32_t, uint16_t>;  // one element's bits as loaded
  constexpr int EPC = 16 / sizeof(scalar_t);      // elements a 16-byte chunk
  constexpr int NE = 4 * KS;                      // B elements a thread loads an n-tile
  constexpr int NMT = kFloat ? kSwappedMTFloat : kSwappedMT;
  // A chunks, 8 window units apart, a warp's n-tiles meet: 16 units each in 16-bit (an m16n8k16 k-step), 8 in
  // float32 (m16n8k8)
  constexpr int NCH = kFloat ? NNT + 2 * KS - 1 : NNT + 2 * (KS - 1);
  constexpr int kGroups = CB / (16 * NMT);        // channel groups of warps
  // TMA: 16-bit stages the other input's rows and the band by the copy engine; float32 only the band, its rows
  // staged by cp.async (a warp's 16 float32 channels are 64 bytes, not the 128-byte swizzle the ldmatrix reads)
  constexpr bool kStageTma = TMA && !kFloat;
  static_assert(!kStageTma || 16 * NMT * sizeof(scalar_t) == kSwappedBoxBytes,
                "the copy engine's boxes are one warp's 64 channels of a 16-bit type");
  // (1024: the copy engine's 128-byte swizzle is a function of the shared-memory address; see forward_smem)
  extern __shared__ __align__(1024) unsigned char swapped_smem[];
  unsigned char* const smem_bytes = swapped_smem;
  int* window_table = reinterpret_cast<int*>(smem_bytes + t.table_offset);  // [window]
  scalar_t* os = reinterpret_cast<scalar_t*>(smem_bytes);  // epilogue [CB][cols], over the stage buffers
  const Bits* grad_bits = reinterpret_cast<const Bits*>(grad);
  const int s2 = g.s2, e = g.d - g.P, R = g.R;
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32, nwarps = blockDim.x / 32;
  const int q = warp % s2, cgroup = warp / s2 % kGroups, nt0 = NNT * (warp / (s2 * kGroups));
  const int gq = lane >> 2, tq = lane & 3;
  const int k0 = kFloat ? tq : 2 * tq;  // the thread's first k of a k-step (B: b0's row)
  const int64_t DD = int64_t(g.D) * g.D, plane = g.H * g.W;
  const float scale = g.inv_C;
  // 16-bit A by ldmatrix.trans: lanes 0-7 / 8-15 / 16-23 / 24-31 address window units 0-7 / 0-7 / 8-15 / 8-15 of a
  // chunk at channels +0 / +8 / +0 / +8, which become a0 / a1 / a2 / a3 (m = channels, k = units)
  const int a_unit = (lane & 7) + 8 * (lane >> 4), a_channel = 8 * ((lane >> 3) & 1);
  // The thread's B elements B[k = k0 + swapped_b_k(i)][n = gq] lie in the band where 0 <= k - gq <= 2R.
  uint32_t band_mask = 0;
#pragma unroll
  for (int i = 0; i < NE; ++i) {
    const int d = k0 + swapped_b_k<kFloat>(i) - gq;
    if (d >= 0 && d <= 2 * R) band_mask |= 1u << i;
  }
  // grad2 steps one window unit (s2 columns) and one displacement back per element: s2*DD - 1 elements
  const int unit_step = int(int64_t(s2) * DD - 1);
  // TMA: one barrier a stage buffer (the __syncthreads before a block's first row publishes them)
  StageBarriers barriers(smem_address(smem_bytes + t.barrier_offset));
  if constexpr (TMA) {
    // the layout the copy engine writes would not be the mma's (16-bit stages), or its boxes would be misaligned
    if (smem_address(smem_bytes) % (kStageTma ? 1024 : 128) != 0) __trap();
    barriers.init(2);
  }

  for (int64_t bid = blockIdx.x; bid < t.blocks; bid += gridDim.x) {
    const auto [b, qy, yt, ct, xt] = class_tile(bid, s2, t.n_ytiles, t.n_ctiles, t.n_xtiles);
    const int X0 = xt * t.cols, c0 = ct * CB, Y = qy + s2 * yt;
    // the other input's rows Y + s2*(m - R) inside the image: one contiguous range of m
    int m_lo = 0, m_hi = 2 * R;
    while (m_lo <= m_hi && Y + int64_t(s2) * (m_lo - R) < 0) ++m_lo;
    while (m_hi >= m_lo && Y + int64_t(s2) * (m_hi - R) >= g.H) --m_hi;

    // The window's pixels in shared-memory order (class, unit): their element offsets within a row of the other
    // input (x * C; plan_backward_swapped_nhwc bounds W * C), -1 outside the image. (TMA: the boxes' own.)
    if constexpr (!kStageTma) {
      for (int w = threadIdx.x; w < t.window; w += blockDim.x) {
        const int64_t xw = int64_t(X0) - int64_t(s2) * R + w / t.u2 + int64_t(s2) * (w % t.u2);
        window_table[w] = (xw >= 0 && xw < g.W) ? int(xw * g.C) : -1;
      }
    }

    // Where this thread's B elements come from, per n-tile: offsets (elements, 32-bit: plan_backward_swapped_nhwc
    // bounds them) within the grad_out row of the walked row m, and which of them exist.
    //  grad1: pixel (Y - e, Xu - e), Xu = X0 + q + s2*u, u = 8*(nt0 + n) + gq; element oi = k - gq of row p = m - R
    //  grad2: pixel (Y - e - p*s2, Xw - e), Xw = X0 + q + s2*(w - R), w = 8*(nt0 + n) + k; oi = 2R + gq - k of
    //         row p = R - m
    // TMA: byte offsets within the band box, whose column 0 is grad1's pixel Xu - e at u = 0, q = 0 (X0 - e) and
    // grad2's Xw - e at w = 0, q = 0 (X0 - e - s2*R); the copy engine zero-fills what lies off grad_out, so only the
    // band's own mask remains.
    int offset[NNT];
    uint32_t mask[NNT];
    const bool y_ok = Y < g.H;
#pragma unroll
    for (int n = 0; n < NNT; ++n) {
      const int u0 = 8 * (nt0 + n);
      if constexpr (TMA) {
        const int row = kGrad2 ? 2 * R + gq - k0 : k0 - gq, column = q + s2 * (u0 + (kGrad2 ? k0 : gq));
        mask[n] = band_mask;
        const int shifted = column + (kGrad2 ? maps.band.shift2 : maps.band.shift1);
        offset[n] = row * (kGrad2 ? maps.band.pitch2 : maps.band.pitch1) + shifted * int(sizeof(scalar_t));
      } else if constexpr (kGrad2) {
        const int64_t x_first = int64_t(X0) + q - e + int64_t(s2) * (u0 + k0 - R);  // column of element 0
        uint32_t m_n = 0;
#pragma unroll
        for (int i = 0; i < NE; ++i) {
          const int64_t x = x_first + int64_t(s2) * swapped_b_k<kFloat>(i);
          if (x >= 0 && x < g.Wo) m_n |= 1u << i;
        }
        mask[n] = y_ok ? (band_mask & m_n) : 0u;
        offset[n] = int(x_first * DD + 2 * R + gq - k0);
      } else {
        const int64_t x = int64_t(X0) + q + int64_t(s2) * (u0 + gq) - e;
        const int64_t y = int64_t(Y) - e;
        const bool ok = y_ok && y >= 0 && y < g.Ho && x >= 0 && x < g.Wo;
        mask[n] = ok ? band_mask : 0u;
        offset[n] = int(x * DD + k0 - gq);
      }
    }
    // grad_out row of walked row m, at its p's run; ok false (and row 0 read instead) where that output row does not
    // exist (grad2; grad1's row is the block's own, in the masks)
    auto grad_row = [&](int m, bool& ok) -> const Bits* {
      if constexpr (kGrad2) {
        const int p = R - m;
        const int64_t y = int64_t(Y) - e - int64_t(p) * s2;
        ok = y >= 0 && y < g.Ho;
        return grad_bits + ((b * g.Ho + (ok ? y : 0)) * g.Wo) * DD + int64_t(p + R) * g.D;
      } else {
        ok = true;
        return grad_bits + ((b * g.Ho + std::max<int64_t>(int64_t(Y) - e, 0)) * g.Wo) * DD + int64_t(m) * g.D;
      }
    };
    Bits raw[NNT][NE];
    auto load_band = [&](int m) {
      bool row_ok;
      const Bits* row = grad_row(m, row_ok);
#pragma unroll
      for (int n = 0; n < NNT; ++n) {
        const uint32_t mk = row_ok ? mask[n] : 0u;
        const Bits* src = row + offset[n];
#pragma unroll
        for (int i = 0; i < NE; ++i) {
          const int step = kGrad2 ? swapped_b_k<kFloat>(i) * unit_step : swapped_b_k<kFloat>(i);
          raw[n][i] = (mk >> i) & 1u ? src[step] : Bits(0);
        }
      }
    };
    // the previous block's epilogue wrote and read the stage buffers, where the copy engine writes next
    // (float32: the band boxes lie past the epilogue's tile, but the previous block's lanes read them)
    if constexpr (TMA) fence_proxy_async_shared();
    __syncthreads();  // the window table is in place; the previous block's epilogue has left the stage buffers

    // A thread copies one 16-byte part of every kParts-th window pixel (as in the band kernel), each a table
    // lookup, a 32-bit offset from the row and the copy, four pixels at a time: their four lookups first, then the
    // copies. One at a time, each copy waited on its shared-memory load (v91's ncu of this loop's first version,
    // H100: short_scoreboard 2.5 stalls an issue in grad1).
    constexpr int kParts = CB / EPC;  // 16-byte chunks a staged pixel
    constexpr int kBatch = 4;
    const int part = threadIdx.x % kParts, w_step = blockDim.x / kParts;
    const bool part_ok = c0 + int64_t(part) * EPC < g.C;
    const uint32_t stage_base = smem_address(smem_bytes) + part * 16;
    auto issue = [&](int m, int buffer) {
      if constexpr (TMA) {
        // One thread arms the buffer's barrier with the row's bytes and issues its boxes (16-bit: group, class). A
        // box's columns off the image and channels past C are zero-filled (their bytes still count); groups wholly
        // past C are not copied: their channels' sums are never stored, and a channel's products meet no other's.
        // The band's box: the D displacements (rows) of grad_out's row this walked row meets, from the column at
        // which the box's offsets start (see offset[] above).
        if (threadIdx.x == 0) {
          const uint32_t bar = barriers[buffer];
          const int band_pitch = kGrad2 ? maps.band.pitch2 : maps.band.pitch1;
          if constexpr (kStageTma) {
            const uint32_t stage = smem_address(smem_bytes) + uint32_t(buffer * t.b_bytes);
            const TensorMapBytes& map = kGrad2 ? maps.f1 : maps.f2;
            const int y = Y + s2 * (m - R);  // inside the image: m_lo .. m_hi
            const int groups = int(std::min<int64_t>(kGroups, (g.C - c0 + 16 * NMT - 1) / (16 * NMT)));
            mbarrier_expect_bytes(bar, uint32_t(groups * s2 * t.u2 * kSwappedBoxBytes + g.D * band_pitch));
#pragma unroll 1
            for (int group = 0; group < groups; ++group)
#pragma unroll 1
              for (int cls = 0; cls < s2; ++cls)
                tma_load_4d(stage + uint32_t((group * s2 + cls) * t.u2 * kSwappedBoxBytes), map,
                            c0 + group * 16 * NMT, X0 - s2 * R + cls, y, int(b), bar);
          } else {
            mbarrier_expect_bytes(bar, uint32_t(g.D * band_pitch));
          }
          const uint32_t band = smem_address(smem_bytes + maps.band.offset) + uint32_t(buffer * maps.band.bytes);
          if constexpr (kGrad2) {
            tma_load_4d(band, maps.band2, X0 - e - s2 * R - maps.band.shift2, Y - e - s2 * (R - m),
                        (2 * R - m) * g.D, int(b), bar);
          } else {
            tma_load_4d(band, maps.band1, X0 - e - maps.band.shift1, Y - e, m * g.D, int(b), bar);
          }
        }
        if constexpr (kStageTma) return;
      }
      const scalar_t* row_other = other + (b * g.H + Y + int64_t(s2) * (m - R)) * g.W * g.C + c0 + part * EPC;
      const uint32_t dst = stage_base + uint32_t(buffer * t.b_bytes);
      for (int w0 = threadIdx.x / kParts; w0 < t.window; w0 += kBatch * w_step) {
        int offset[kBatch];
#pragma unroll
        for (int k = 0; k < kBatch; ++k) {
          const int w = w0 + k * w_step;
          offset[k] = w < t.window ? window_table[w] : -1;
        }
#pragma unroll
        for (int k = 0; k < kBatch; ++k) {
          const int w = w0 + k * w_step;
          if (w >= t.window) break;
          const bool valid = part_ok && offset[k] >= 0;
          cp_async_16(dst + uint32_t(w * t.pitch), valid ? row_other + offset[k] : other, valid);
        }
      }
      cp_async_commit();
    };

    float acc[NMT][NNT][4];
#pragma unroll
    for (int i = 0; i < NMT; ++i)
#pragma unroll
      for (int n = 0; n < NNT; ++n)
#pragma unroll
        for (int r = 0; r < 4; ++r) acc[i][n][r] = 0.f;

    if (m_lo <= m_hi) {
      issue(m_lo, 0);
      if constexpr (!TMA) load_band(m_lo);
    }
    for (int m = m_lo; m <= m_hi; ++m) {
      const int it = m - m_lo;
      if (m < m_hi) issue(m + 1, (it + 1) % 2);
      if constexpr (!kStageTma) {
        if (m < m_hi) cp_async_wait<1>(); else cp_async_wait<0>();
        __syncthreads();  // this row's window is in place
      }
      if constexpr (TMA) {
        const int buffer = it % 2;
        barriers.wait(buffer);  // this row's band (16-bit: and window) landed, visible here
        // The band from its box: grad1's elements step down the box's rows (oi), grad2's a window unit on (s2
        // columns right, one row up). In 32-bit shared addresses, an n-tile's elements are one address plus
        // multiples of a step every thread shares: ptxas keeps the multiples, where with generic pointers it
        // reloaded the step and multiplied for each element (295 instructions a walked row in the sm_90a SASS of
        // FlowNetC's bfloat16 grad1, against 259 this way and 245 for the global loads this replaces).
        const uint32_t box = smem_address(smem_bytes) + uint32_t(maps.band.offset + buffer * maps.band.bytes);
        const int element_step = kGrad2 ? s2 * int(sizeof(scalar_t)) - maps.band.pitch2 : maps.band.pitch1;
#pragma unroll
        for (int n = 0; n < NNT; ++n) {
          const uint32_t first = box + uint32_t(offset[n]);
#pragma unroll
          for (int i = 0; i < NE; ++i) {
            const uint32_t at = first + uint32_t(swapped_b_k<kFloat>(i) * element_step);
            raw[n][i] = (mask[n] >> i) & 1u ? ld_shared_bits<Bits>(at) : Bits(0);
          }
        }
      }
      if constexpr (kFloat) {
        // B split into TF32 hi and lo once for the row: b0 = element 2j (k tq + 8j), b1 = 2j + 1 (k tq + 8j + 4)
        typename Mma::B bfrag[NNT][2 * KS];
#pragma unroll
        for (int n = 0; n < NNT; ++n)
#pragma unroll
          for (int j = 0; j < 2 * KS; ++j) {
            const uint32_t pair[2] = {raw[n][2 * j], raw[n][2 * j + 1]};
            bfrag[n][j] = Mma::template split<2>(pair);
          }
        if constexpr (!TMA) {
          if (m < m_hi) load_band(m + 1);  // in flight during this row's products
        }
        // a0 / a1 / a2 / a3 = (channel gq / gq + 8 / gq / gq + 8, unit tq / tq / tq + 4 / tq + 4) of a chunk
        const unsigned char* as = smem_bytes + size_t(it % 2) * t.b_bytes +
                                  (size_t(q) * t.u2 + 8 * nt0 + tq) * t.pitch +
                                  (size_t(16 * NMT * cgroup) + gq) * sizeof(float);
#pragma unroll
        for (int i = 0; i < NMT; ++i) {
#pragma unroll
          for (int j = 0; j < NCH; ++j) {
            const unsigned char* p = as + size_t(8 * j) * t.pitch + 16 * i * sizeof(float);
            uint32_t a_raw[4];
            a_raw[0] = *reinterpret_cast<const uint32_t*>(p);
            a_raw[1] = *reinterpret_cast<const uint32_t*>(p + 8 * sizeof(float));
            a_raw[2] = *reinterpret_cast<const uint32_t*>(p + 4 * t.pitch);
            a_raw[3] = *reinterpret_cast<const uint32_t*>(p + 4 * t.pitch + 8 * sizeof(float));
            const typename Mma::A a = Mma::template split<4>(a_raw);
#pragma unroll
            for (int n = 0; n < NNT; ++n) {
              // chunk j is k-step j - n of n-tile n where that is below 2 * KS
              if (j < n || j - n >= 2 * KS) continue;
              Mma::mma(acc[i][n], a, bfrag[n][j - n]);
            }
          }
        }
      } else {
        uint32_t bfrag[NNT][KS][2];
#pragma unroll
        for (int n = 0; n < NNT; ++n)
#pragma unroll
          for (int ks = 0; ks < KS; ++ks)
#pragma unroll
            for (int h = 0; h < 2; ++h)
              bfrag[n][ks][h] = uint32_t(raw[n][4 * ks + 2 * h]) | (uint32_t(raw[n][4 * ks + 2 * h + 1]) << 16);
        if constexpr (!TMA) {
          if (m < m_hi) load_band(m + 1);  // in flight during this row's products
        }
        // TMA: the warp's rows of its channel group; chunk 2i + a_channel / 8 of row r at its swizzled place,
        // r & 7 = lane & 7 (rows start at multiples of 8: u2 and the chunks' 8 units are)
        const unsigned char* as =
            TMA ? smem_bytes + size_t(it % 2) * t.b_bytes +
                      (size_t(cgroup * s2 + q) * t.u2 + 8 * nt0 + a_unit) * kSwappedBoxBytes
                : smem_bytes + size_t(it % 2) * t.b_bytes + (size_t(q) * t.u2 + 8 * nt0 + a_unit) * t.pitch +
                      (size_t(16 * NMT * cgroup) + a_channel) * sizeof(scalar_t);
        const size_t row_bytes = TMA ? kSwappedBoxBytes : t.pitch;
#pragma unroll
        for (int i = 0; i < NMT; ++i) {
          const int column = TMA ? 16 * ((2 * i + a_channel / 8) ^ (lane & 7)) : 16 * i * int(sizeof(scalar_t));
#pragma unroll
          for (int j = 0; j < NCH; ++j) {
            uint32_t a[4];
            ldmatrix_x4_trans_bytes(a, as + size_t(8 * j) * row_bytes + column);
#pragma unroll
            for (int n = 0; n < NNT; ++n) {
              // chunk j is k-step (j - n) / 2 of n-tile n where that is whole and below KS
              if ((j - n) % 2 != 0 || j < n || (j - n) / 2 >= KS) continue;
              const int ks = (j - n) / 2;
              mma_16816<scalar_t>(acc[i][n], a, bfrag[n][ks][0], bfrag[n][ks][1]);
            }
          }
        }
      }
      __syncthreads();  // buffer it % 2 is consumed
    }

    // Tiles to shared memory (rounded once), then contiguous runs along x of one channel row of the NCHW gradient.
    // Fragment element r of lane (gq, tq): channel 16*i + gq + 8*(r/2), unit 8*n + 2*tq + r%2.
#pragma unroll
    for (int i = 0; i < NMT; ++i)
#pragma unroll
      for (int n = 0; n < NNT; ++n)
#pragma unroll
        for (int r = 0; r < 4; ++r) {
          const int channel = 16 * (NMT * cgroup + i) + gq + 8 * (r >> 1);
          const int col = q + s2 * (8 * (nt0 + n) + 2 * tq + (r & 1));
          os[channel * t.cols + col] = static_cast<scalar_t>(acc[i][n][r] * scale);
        }
    __syncthreads();
    if (Y < g.H) {
      const int e_lane = pinned(lane), e_warp = pinned(warp);  // (see pinned)
      const int n_cols = int(std::min<int64_t>(t.cols, g.W - X0));
      const RunStores<scalar_t> stores(runs_in_chunks(out, g.W, t.cols), n_cols, e_lane);
      for (int row = e_warp * stores.rows + stores.row_in_warp; row < CB; row += nwarps * stores.rows) {
        const int64_t c = c0 + row;
        if (c >= g.C) break;
        stores.copy(out + (b * g.C + c) * plane + int64_t(Y) * g.W + X0, os + int64_t(row) * t.cols, n_cols);
      }
    }
  }
#elif defined(__CUDA_ARCH__)
  __trap();  // see correlation_forward_mma_nhwc
#endif
}

// k-steps of 16 window units an n-tile of 8 output units needs (8 + 2R), 0 past the instantiated three (R > 20).
int swapped_backward_ks(const Geometry& g) {
  const int64_t need = ceil_div(8 + 2 * int64_t(g.R), 16);
  return need <= 3 ? static_cast<int>(need) : 0;
}

// The band boxes' layout (SwappedBand) from byte `offset` (a multiple of 128): D rows a box of the columns grad1's
// lanes read (cols, from X0 - e) and grad2's (window, from X0 - e - s2*R), each from the 16-byte boundary at or
// before its first (X0 is whole chunks: cols is a multiple of 8) and rounded up by swapped_band_columns, at 128
// bytes.
SwappedBand swapped_band(const Geometry& g, int cols, int window, size_t offset, size_t element_size) {
  const int64_t chunk = 16 / int64_t(element_size);
  // columns from the boundary at or before column `first` to it
  const auto before = [&](int64_t first) { return int((first % chunk + chunk) % chunk); };
  SwappedBand band;
  band.shift1 = before(-int64_t(g.d - g.P));
  band.shift2 = before(-int64_t(g.d - g.P) - int64_t(g.s2) * g.R);
  band.pitch1 = int(swapped_band_columns(cols + band.shift1) * int64_t(element_size));
  band.pitch2 = int(swapped_band_columns(window + band.shift2) * int64_t(element_size));
  band.offset = offset;
  band.bytes = size_t(ceil_div(int64_t(g.D) * std::max(band.pitch1, band.pitch2), 128) * 128);
  return band;
}

// Where the band boxes start in a copy-engine tiling whose stage buffers are b_bytes each: after the two buffers
// (16-bit, staged by the copy engine) or after the cp.async layout's window table (float32), at 128 bytes.
size_t swapped_band_offset(size_t b_bytes, int window, bool is_float) {
  return is_float ? size_t(ceil_div(int64_t(2 * b_bytes + sizeof(int) * size_t(window)), 128) * 128) : 2 * b_bytes;
}

// CB: 128 or 256 for 16-bit, kSwappedCBFloat for float32; nnt: n-tiles a warp (2 or 3), 0 for the one that pads a
// class row less (3 on a tie); tma: stage by the copy engine where this tiling allows it (t.tma says whether it
// does; only where the cp.async layout fits too, so that the cp.async kernels can always take the call).
bool plan_backward_swapped_nhwc(const Geometry& g, int CB, int nnt, size_t element_size, size_t smem_limit, bool tma,
                                NhwcSwappedTiling& t) {
  const int KS = swapped_backward_ks(g);
  const bool is_float = element_size == 4;
  if (KS == 0 || g.s2 > 8) return false;
  if (is_float ? CB != kSwappedCBFloat : (element_size != 2 || (CB != 128 && CB != 256))) return false;
  t.cb = CB;
  t.ks = KS;
  const int groups = CB / (16 * (is_float ? kSwappedMTFloat : kSwappedMT));
  const int max_n_groups = kSwappedMaxThreads / (32 * g.s2 * groups);
  if (max_n_groups < 1) return false;  // s2 = 8 at 256 channels
  const int64_t class_w = ceil_div(g.W, g.s2), class_h = ceil_div(g.H, g.s2);
  // units of a class row an x tile of NNT-tile warps covers, and the units those tiles pad the row to
  auto n_groups_for = [&](int n) {
    return static_cast<int>(std::clamp<int64_t>(ceil_div(class_w, 8 * n), 1, max_n_groups));
  };
  auto padded = [&](int n) {
    const int64_t units = 8 * int64_t(n) * n_groups_for(n);
    return ceil_div(class_w, units) * units;
  };
  t.nnt = nnt != 0 ? nnt : padded(2) < padded(3) ? 2 : 3;
  if (t.nnt != 2 && t.nnt != 3) return false;
  t.n_groups = n_groups_for(t.nnt);
  t.nt = t.nnt * t.n_groups;
  t.u2 = 8 * (t.nt - 1) + 16 * KS;
  t.window = g.s2 * t.u2;
  t.cols = g.s2 * 8 * t.nt;
  t.threads = 32 * g.s2 * groups * t.n_groups;
  // 16 bytes past the channels: the 8 rows one ldmatrix phase reads fall on distinct bank groups; float32, 32: a
  // pitch of 8 words mod 32, so that the 32 lanes' A words fall on distinct banks
  t.pitch = int(CB * element_size + (is_float ? 32 : 16));
  t.b_bytes = size_t(g.s2) * t.u2 * t.pitch;
  t.table_offset = 2 * t.b_bytes;  // (the epilogue's CB x cols tile fits one buffer)
  t.smem = t.table_offset + sizeof(int) * size_t(t.window);
  t.barrier_offset = t.table_offset;  // (unused: no barriers)
  t.smem_limit = smem_limit;
  if (t.smem > smem_limit) return false;
  // The copy engine. The band: boxes of at most 256 columns, every coordinate an int (H, W and the displacements are
  // at most kMaxParam, the band's rows D*D). 16-bit stages the rows by it too: whole 64-channel groups a warp
  // (kSwappedMT m-tiles), boxes of at most 256 units s2 apart, unpadded rows of 128 bytes, [channel group][class]
  // [unit], each buffer a multiple of 1024 bytes (u2 is a multiple of 8), then the two buffers' band boxes (D rows
  // each, at 128 bytes) and the two barriers. float32 keeps the cp.async layout above, the band boxes and barriers
  // after its window table. Where that does not fit, the cp.async layout without them.
  const size_t tma_b_bytes = is_float ? t.b_bytes : size_t(g.s2) * t.u2 * CB * element_size;
  const SwappedBand band =
      swapped_band(g, t.cols, t.window, swapped_band_offset(tma_b_bytes, t.window, is_float), element_size);
  const size_t tma_smem = band.offset + 2 * band.bytes + 2 * 8;
  const bool band_fits = t.cols + band.shift1 <= 256 && t.window + band.shift2 <= 256;  // a box's columns
  const bool stages_fit = is_float || (CB % (16 * kSwappedMT) == 0 && int64_t(g.s2) * t.u2 <= 256 &&
                                       g.C + CB <= INT_MAX);
  t.tma = tma && stages_fit && band_fits && g.B <= INT_MAX && g.D <= 256 && g.D * g.D <= INT_MAX &&
          tma_smem <= smem_limit;
  if (t.tma) {
    t.b_bytes = tma_b_bytes;
    t.barrier_offset = band.offset + 2 * band.bytes;
    t.smem = tma_smem;
  }
  // A thread's band offsets are ints within one grad_out row: columns from -(s2*R + |e|) to past the last x tile's
  // units (fewer than 24 past W) and grad2's elements 16 * KS window units on
  const int64_t reach =
      (int64_t(g.W) + int64_t(g.s2) * (g.R + 16 * KS + 32) + 2 * int64_t(g.d) + g.P + 1) * g.D * g.D + g.D;
  if (reach > INT_MAX) return false;
  if (g.W * g.C > INT_MAX) return false;  // the window table's element offsets within a row
  t.n_xtiles = ceil_div(g.W, t.cols);
  t.n_ctiles = ceil_div(g.C, CB);
  t.n_ytiles = class_h;
  t.blocks = g.B * g.s2 * t.n_ytiles * t.n_ctiles * t.n_xtiles;
  return true;
}

template <int KS, int CB, int NNT, typename scalar_t>
void launch_backward_swapped_nhwc(const at::Tensor& grad, const at::Tensor& f1, const at::Tensor& f2,
                                  at::Tensor& grad1, at::Tensor& grad2, const Geometry& g,
                                  const NhwcSwappedTiling& t, cudaStream_t stream) {
  with_float32_split<scalar_t>([&](auto split) {
    constexpr Tf32Split kSplit = decltype(split)::value;
    StageMaps no_maps{};  // (the cp.async kernels read none)
    auto grad1_kernel = correlation_backward_swapped_nhwc<scalar_t, KS, false, kSplit, CB, NNT, false>;
    auto grad2_kernel = correlation_backward_swapped_nhwc<scalar_t, KS, true, kSplit, CB, NNT, false>;
    if (t.tma) {
      // grad: NCHW as band_rows leaves it. float32 stages its rows by cp.async: maps of the band only.
      constexpr bool kStageTma = !std::is_same_v<scalar_t, float>;
      auto grad1_tma = correlation_backward_swapped_nhwc<scalar_t, KS, false, kSplit, CB, NNT, true>;
      auto grad2_tma = correlation_backward_swapped_nhwc<scalar_t, KS, true, kSplit, CB, NNT, true>;
      const int es = int(grad.element_size());
      SwappedMaps maps{};
      maps.band = swapped_band(g, t.cols, t.window, swapped_band_offset(t.b_bytes, t.window, !kStageTma), es);
      if (tma_compiled(grad1_tma) &&
          (!kStageTma || (encode_row_map(f1, g, kSwappedBoxBytes, t.u2, maps.f1) &&
                          encode_row_map(f2, g, kSwappedBoxBytes, t.u2, maps.f2))) &&
          encode_band_map(grad, g, maps.band.pitch1 / es, maps.band1) &&
          encode_band_map(grad, g, maps.band.pitch2 / es, maps.band2)) {
        return launch_gradient_kernels<scalar_t>(grad1_tma, grad2_tma, grad, f1, f2, grad1, grad2, g, t, stream,
                                                 maps);
      }
      // refused: the cp.async kernels, in their own layout (which the plan checked fits), on grad_out
      // channels-last as their band loads read it
      NhwcSwappedTiling plain;
      TORCH_INTERNAL_ASSERT(plan_backward_swapped_nhwc(g, CB, NNT, f1.element_size(), t.smem_limit, false, plain),
                            "the swapped backward's cp.async tiling was planned, yet does not fit");
      return launch_gradient_kernels<scalar_t>(grad1_kernel, grad2_kernel, channels_last(grad, stream), f1, f2,
                                               grad1, grad2, g, plain, stream, no_maps);
    }
    launch_gradient_kernels<scalar_t>(grad1_kernel, grad2_kernel, grad, f1, f2, grad1, grad2, g, t, stream, no_maps);
  });
}

// The instantiation a swapped tiling names.
template <typename scalar_t>
void launch_backward_swapped_nhwc_planned(const at::Tensor& grad, const at::Tensor& f1, const at::Tensor& f2,
                                          at::Tensor& grad1, at::Tensor& grad2, const Geometry& g,
                                          const NhwcSwappedTiling& t, cudaStream_t stream) {
#define DISTANCENET_LAUNCH_SWAPPED(KS, CB, NNT)                                                 \
  if (t.ks == KS && t.cb == CB && t.nnt == NNT)                                                  \
    return launch_backward_swapped_nhwc<KS, CB, NNT, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream)
#define DISTANCENET_LAUNCH_SWAPPED_KS(CB, NNT) \
  DISTANCENET_LAUNCH_SWAPPED(1, CB, NNT);      \
  DISTANCENET_LAUNCH_SWAPPED(2, CB, NNT);      \
  DISTANCENET_LAUNCH_SWAPPED(3, CB, NNT)
  if constexpr (std::is_same_v<scalar_t, float>) {
    DISTANCENET_LAUNCH_SWAPPED_KS(kSwappedCBFloat, 3);
    DISTANCENET_LAUNCH_SWAPPED_KS(kSwappedCBFloat, 2);
  } else {
    DISTANCENET_LAUNCH_SWAPPED_KS(128, 3);
    DISTANCENET_LAUNCH_SWAPPED_KS(128, 2);
    DISTANCENET_LAUNCH_SWAPPED_KS(256, 3);
    DISTANCENET_LAUNCH_SWAPPED_KS(256, 2);
  }
#undef DISTANCENET_LAUNCH_SWAPPED_KS
#undef DISTANCENET_LAUNCH_SWAPPED
  TORCH_INTERNAL_ASSERT(false, "swapped backward tiling of KS = ", t.ks, ", ", t.cb, " channels, ", t.nnt,
                        " n-tiles a warp has no instantiation");
}
