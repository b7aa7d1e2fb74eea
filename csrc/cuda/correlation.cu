// CUDA kernels of distancenet_ops::correlation and ::correlation_backward (schema in csrc/correlation.cpp).
//
// Paths, chosen on the host:
//  * k = 1, s1 = 1 (every FlowNet / PWC-Net configuration), float16 / bfloat16 / float32 on sm_80+, any R forward
//    (13-20 in the 1x3r168 tile only, beyond in launches of at most 41 horizontal displacements) and R <= 24
//    backward (17-24 in the 128-channel tiles only), C a multiple of 16 bytes, the tiling within the block's shared
//    memory: tensor-core band GEMMs on channels-last tensors (one transposing copy for NCHW ones:
//    correlation_layout.cuh's tiled one, or ATen's under DISTANCENET_OPS_CUDA_TRANSPOSE=aten), cp.async staging (the
//    forward's by the tensor copy engine on sm_90 unless DISTANCENET_OPS_CUDA_FORWARD_COPY=cp.async), mma.sync
//    m16n8k16 for 16-bit, 3xTF32 m16n8k8 for float32 (float32-accurate; one TF32 product only where the caller
//    allowed TF32 matmuls), in correlation_mma.cuh (correlation_forward_mma_nhwc; correlation_backward_swapped_nhwc
//    at R <= 20, else correlation_backward_mma_nhwc), whose comments state the tiling.
//  * k = 1, s1 = 1, float32 / float16 / bfloat16 where those do not run (sm_75, wider bands, odd channel counts,
//    or DISTANCENET_OPS_CUDA_LAYOUT=nchw): shared-memory tiled band kernels on plain FFMA with float32
//    accumulation (float32-accurate, no TF32).
//  * k > 1 or s1 > 1 in float16 / bfloat16 / float32, the backward always and the forward where s1 <= 2k: the
//    k = 1, s1 = 1 correlation of the whole window by the kernels above (float32 for 16-bit inputs), then a
//    k x k, stride-s1 average pool (patch_by_pool; DISTANCENET_OPS_CUDA_PATCH forces either way).
//  * everything else (float64, the forward at s1 > 2k): simple gather kernels, one thread per output element.
// Every gradient element is summed by exactly one thread in a fixed order (gather, no atomics), so the backward
// is deterministic. All global offsets are int64; blocks walk a grid-stride loop, so no grid-dimension limit.
//
// Notation (k = 1, s1 = 1): e = d - P, so output pixel (y, x) correlates f1[y+e, x+e] with f2[y+e+p*s2, x+e+o*s2]
// in unpadded coordinates (zero outside), and Ho = H - 2e, Wo = W - 2e. Output columns of one residue class
// x = q (mod s2) only ever meet f2 columns of that class, so tiles group same-class columns ("class units":
// column x0 + q + s2*u) and no loaded column is wasted when s2 = 2.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/util/SmallVector.h>
#include <cuda.h>  // CUtensorMap and its enums (types only: the driver's encoder is looked up at run time)
#include <torch/library.h>

#include <algorithm>
#include <climits>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <optional>
#include <tuple>
#include <utility>
#include <vector>
#include <type_traits>

namespace distancenet_ops {
namespace {

constexpr int kMaxThreads = 256;
constexpr size_t kForwardSmemBytes = 32 * 1024;   // leaves room for several blocks per SM on every arch
constexpr size_t kBackwardSmemBytes = 40 * 1024;  // under the 48 KiB static limit: no opt-in attribute needed
constexpr int64_t kMaxParam = 1 << 20;             // keeps the int shape arithmetic in the kernels exact

struct Geometry {
  int64_t B, C, H, W, Ho, Wo;
  int k, d, s1, s2, P, R, D;
  float inv_C;  // the 1/C output scale of the k = 1 kernels, divided on the host (see check_and_describe)
};

int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

Geometry check_and_describe(const at::Tensor& input1, const at::Tensor& input2, int64_t kernel_size,
                            int64_t max_displacement, int64_t stride1, int64_t stride2, int64_t padding) {
  TORCH_CHECK(input1.defined() && input2.defined(), "correlation: input1 and input2 must be defined tensors");
  TORCH_CHECK(input1.is_cuda() && input2.is_cuda(), "correlation (cuda): input1 and input2 must be CUDA tensors, got ",
              input1.device(), " and ", input2.device());
  TORCH_CHECK(input1.device() == input2.device(), "correlation: input1 and input2 must be on the same device, got ",
              input1.device(), " and ", input2.device());
  TORCH_CHECK(input1.dim() == 4, "correlation: input1 must be 4-D (batch, channels, height, width), got ",
              input1.dim(), "-D with shape ", input1.sizes());
  TORCH_CHECK(input1.sizes() == input2.sizes(), "correlation: input1 and input2 must have the same shape, got ",
              input1.sizes(), " and ", input2.sizes());
  TORCH_CHECK(input1.scalar_type() == input2.scalar_type(), "correlation: input1 and input2 must have the same dtype, got ",
              input1.scalar_type(), " and ", input2.scalar_type());
  const auto dtype = input1.scalar_type();
  TORCH_CHECK(dtype == at::kFloat || dtype == at::kDouble || dtype == at::kHalf || dtype == at::kBFloat16,
              "correlation: inputs must be float16, bfloat16, float32 or float64, got ", dtype);
  TORCH_CHECK(kernel_size >= 1 && kernel_size % 2 == 1,
              "correlation: kernel_size must be a positive odd int (the patch has a centre), got ", kernel_size);
  TORCH_CHECK(max_displacement >= 0, "correlation: max_displacement must be non-negative, got ", max_displacement);
  TORCH_CHECK(stride1 >= 1, "correlation: stride1 must be positive, got ", stride1);
  TORCH_CHECK(stride2 >= 1, "correlation: stride2 must be positive, got ", stride2);
  TORCH_CHECK(padding >= 0, "correlation: padding must be non-negative, got ", padding);
  TORCH_CHECK(kernel_size <= kMaxParam && max_displacement <= kMaxParam && stride1 <= kMaxParam &&
                  stride2 <= kMaxParam && padding <= kMaxParam,
              "correlation: kernel_size, max_displacement, strides and padding must be at most ", kMaxParam);
  Geometry g;
  g.B = input1.size(0);
  g.C = input1.size(1);
  g.H = input1.size(2);
  g.W = input1.size(3);
  TORCH_CHECK(g.C >= 1, "correlation: inputs must have at least one channel, got shape ", input1.sizes());
  TORCH_CHECK(g.H <= kMaxParam && g.W <= kMaxParam, "correlation: height and width must be at most ", kMaxParam,
              ", got ", input1.sizes());
  g.k = static_cast<int>(kernel_size);
  g.d = static_cast<int>(max_displacement);
  g.s1 = static_cast<int>(stride1);
  g.s2 = static_cast<int>(stride2);
  g.P = static_cast<int>(padding);
  g.R = g.d / g.s2;
  g.D = 2 * g.R + 1;
  const int64_t border = g.d + (g.k - 1) / 2;
  const int64_t span_h = g.H + 2 * g.P - 2 * border, span_w = g.W + 2 * g.P - 2 * border;
  g.Ho = span_h > 0 ? ceil_div(span_h, g.s1) : 0;
  g.Wo = span_w > 0 ? ceil_div(span_w, g.s1) : 0;
  // Divided here, IEEE-rounded by the host: on the device a correctly rounded reciprocal (__frcp_rn) is a slow-path
  // subroutine that cost the FFMA kernels 16-27 registers at sm_90, and an approximate one adds an ulp wherever C is
  // not a power of two.
  g.inv_C = 1.0f / static_cast<float>(g.C);
  TORCH_CHECK(g.Ho > 0 && g.Wo > 0, "correlation: the output would be empty: inputs of ", g.H, "x", g.W,
              " with padding ", g.P, " must exceed twice max_displacement + kernel_size//2 = ", 2 * border,
              " in height and width");
  return g;
}

template <typename T>
__device__ __forceinline__ float to_float(T v) { return static_cast<float>(v); }

int grid_for(int64_t blocks) { return static_cast<int>(std::min<int64_t>(blocks, INT_MAX)); }

// The tile of grid block `bid` in the tiled kernels' grid order (image b, row class qy mod s2, y tile, middle tile,
// x tile; x tiles fastest). The middle tiles are displacement rows p in the forward kernels, channel blocks in the
// channels-last backward.
struct ClassTile {
  int64_t b;
  int qy, yt, mid, xt;
};
__device__ __forceinline__ ClassTile class_tile(int64_t bid, int s2, int64_t n_ytiles, int64_t n_mid,
                                                int64_t n_xtiles) {
  ClassTile tile;
  tile.xt = int(bid % n_xtiles); bid /= n_xtiles;
  tile.mid = int(bid % n_mid); bid /= n_mid;
  tile.yt = int(bid % n_ytiles); bid /= n_ytiles;
  tile.qy = int(bid % s2);
  tile.b = bid / s2;
  return tile;
}

// ---- generic path: any k, s1, dtype. One thread per output element; bound by latency, kept for correctness. ----

template <typename scalar_t>
__global__ void correlation_forward_generic(const scalar_t* __restrict__ f1, const scalar_t* __restrict__ f2,
                                            scalar_t* __restrict__ out, Geometry g, int64_t n) {
  using acc_t = at::opmath_type<scalar_t>;
  const acc_t scale = acc_t(1) / (acc_t(g.k) * acc_t(g.k) * acc_t(g.C));
  const int64_t plane = g.H * g.W, DD = int64_t(g.D) * g.D;
  for (int64_t idx = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; idx < n; idx += int64_t(blockDim.x) * gridDim.x) {
    const int64_t x = idx % g.Wo;
    const int64_t y = (idx / g.Wo) % g.Ho;
    const int64_t ch = (idx / (g.Wo * g.Ho)) % DD;
    const int64_t b = idx / (g.Wo * g.Ho * DD);
    const int64_t p = ch / g.D - g.R, o = ch % g.D - g.R;
    const scalar_t* base1 = f1 + b * g.C * plane;
    const scalar_t* base2 = f2 + b * g.C * plane;
    acc_t acc = 0;
    for (int j = 0; j < g.k; ++j) {
      const int64_t y1 = y * g.s1 + g.d + j - g.P, y2 = y1 + p * g.s2;  // unpadded rows
      if (y1 < 0 || y1 >= g.H || y2 < 0 || y2 >= g.H) continue;
      for (int i = 0; i < g.k; ++i) {
        const int64_t x1 = x * g.s1 + g.d + i - g.P, x2 = x1 + o * g.s2;
        if (x1 < 0 || x1 >= g.W || x2 < 0 || x2 >= g.W) continue;
        const scalar_t* a = base1 + y1 * g.W + x1;
        const scalar_t* bb = base2 + y2 * g.W + x2;
        for (int64_t c = 0; c < g.C; ++c) acc += acc_t(a[c * plane]) * acc_t(bb[c * plane]);
      }
    }
    out[idx] = static_cast<scalar_t>(acc * scale);
  }
}

// grad1[b,c,h,w] = scale * sum over (p, o, j, i) with h = y*s1 + d + j - P, w = x*s1 + d + i - P for a valid output
// (y, x) of grad[b, (p,o), y, x] * f2[b, c, h + p*s2, w + o*s2]. kGrad2 computes grad2 instead: for f2's pixel
// (h, w) the f1 pixel is (h - p*s2, w - o*s2) and (y, x) follows from it.
template <typename scalar_t, bool kGrad2>
__global__ void correlation_backward_generic(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ other,
                                             scalar_t* __restrict__ out, Geometry g, int64_t n) {
  using acc_t = at::opmath_type<scalar_t>;
  const acc_t scale = acc_t(1) / (acc_t(g.k) * acc_t(g.k) * acc_t(g.C));
  const int64_t plane = g.H * g.W, DD = int64_t(g.D) * g.D;
  for (int64_t idx = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; idx < n; idx += int64_t(blockDim.x) * gridDim.x) {
    const int64_t w = idx % g.W;
    const int64_t h = (idx / g.W) % g.H;
    const int64_t c = (idx / plane) % g.C;
    const int64_t b = idx / (plane * g.C);
    const scalar_t* other_bc = other + (b * g.C + c) * plane;
    const scalar_t* grad_b = grad + b * DD * g.Ho * g.Wo;
    acc_t acc = 0;
    for (int64_t p = -g.R; p <= g.R; ++p) {
      const int64_t h1 = kGrad2 ? h - p * g.s2 : h;     // row in f1
      const int64_t h_other = kGrad2 ? h1 : h + p * g.s2;  // row of the other factor
      if (h1 < 0 || h1 >= g.H || h_other < 0 || h_other >= g.H) continue;
      for (int64_t o = -g.R; o <= g.R; ++o) {
        const int64_t w1 = kGrad2 ? w - o * g.s2 : w;
        const int64_t w_other = kGrad2 ? w1 : w + o * g.s2;
        if (w1 < 0 || w1 >= g.W || w_other < 0 || w_other >= g.W) continue;
        const acc_t factor = acc_t(other_bc[h_other * g.W + w_other]);
        const scalar_t* grad_po = grad_b + ((p + g.R) * g.D + (o + g.R)) * g.Ho * g.Wo;
        acc_t sum = 0;
        for (int j = 0; j < g.k; ++j) {
          const int64_t ty = h1 + g.P - g.d - j;  // = y * s1
          if (ty < 0 || ty % g.s1 != 0 || ty / g.s1 >= g.Ho) continue;
          for (int i = 0; i < g.k; ++i) {
            const int64_t tx = w1 + g.P - g.d - i;
            if (tx < 0 || tx % g.s1 != 0 || tx / g.s1 >= g.Wo) continue;
            sum += acc_t(grad_po[(ty / g.s1) * g.Wo + tx / g.s1]);
          }
        }
        acc += sum * factor;
      }
    }
    out[idx] = static_cast<scalar_t>(acc * scale);
  }
}

// ---- fast forward, k = 1, s1 = 1 --------------------------------------------------------------------------------
// Block tile: output columns [x0, x0 + s2*txn) (all s2 classes, txn class units each), ny output rows of one row
// class (y = yb + s2*j) and np vertical displacements p0..p0+np-1, all D horizontal ones. Rows of one class meet
// f2 rows of that class only, so the block needs ny + np - 1 f2 rows: f1 is read once per p-tile and each f2 row
// serves up to ny (y, p) pairs. Channels stream through shared memory cc at a time (floats, converted on load).
// Thread: one (j, p, class q) and a TX x TO register tile of (x, o): per channel it reads TX f1 values and a
// TX+TO-1 window of f2 (the band slides one class column per o) for TX*TO FFMAs. Bound: FFMA issue and shared
// loads (~2 FFMA per LDS), then L2 traffic (~19 FMA per loaded float at FlowNetC sizes).
constexpr int forward_tx(int to) { return to >= 5 ? 4 : 8; }

struct ForwardTiling {
  int nxs;    // x sub-tiles per class (threads along x)
  int txn;    // class units per tile = nxs * TX
  int nob;    // o-blocks of TO
  int np, ny;
  int cc;     // channels per shared-memory stage
  int uw;     // f2 window, class units = txn + nob*TO - 1
  int f1_pitch, f2_pitch;  // shared row pitches (floats), padded against bank conflicts
  int threads;
  int64_t n_xtiles, n_ptiles, n_ytiles, blocks;
  size_t smem;
};

template <typename scalar_t, int TO>
__global__ void __launch_bounds__(kMaxThreads)
correlation_forward_k1(const scalar_t* __restrict__ f1, const scalar_t* __restrict__ f2, scalar_t* __restrict__ out,
                       Geometry g, ForwardTiling t) {
  constexpr int TX = forward_tx(TO);
  extern __shared__ float smem[];
  const int s2 = g.s2, e = g.d - g.P;
  const int f1_row = s2 * t.txn, f2_row = s2 * t.uw, rows2 = t.ny + t.np - 1;
  float* f1s = smem;                                // [cc][ny][f1_pitch]: tile columns in global order
  float* f2s = smem + t.cc * t.ny * t.f1_pitch;     // [cc][rows2][f2_pitch]
  int rest = threadIdx.x;
  const int xs = rest % t.nxs; rest /= t.nxs;
  const int q = rest % s2; rest /= s2;
  const int ob = rest % t.nob; rest /= t.nob;
  const int pl = rest % t.np;
  const int j = rest / t.np;
  const int64_t plane = g.H * g.W;
  const float scale = g.inv_C;
  const int64_t total = g.B * s2 * t.n_ytiles * t.n_ptiles * t.n_xtiles;

  for (int64_t bid = blockIdx.x; bid < total; bid += gridDim.x) {
    const auto [b, qy, yt, pt, xt] = class_tile(bid, s2, t.n_ytiles, t.n_ptiles, t.n_xtiles);
    const int x0 = xt * s2 * t.txn;
    const int p0 = -g.R + pt * t.np;
    const int yb = qy + s2 * yt * t.ny;
    const scalar_t* f1b = f1 + b * g.C * plane;
    const scalar_t* f2b = f2 + b * g.C * plane;

    float acc[TX][TO];
#pragma unroll
    for (int a = 0; a < TX; ++a)
#pragma unroll
      for (int o = 0; o < TO; ++o) acc[a][o] = 0.f;

    for (int c0 = 0; c0 < g.C; c0 += t.cc) {
      __syncthreads();  // the previous stage is consumed
      // Stage f1: consecutive threads take consecutive global columns (col = q + s2*u) for coalescing.
      for (int v = threadIdx.x; v < t.cc * t.ny * f1_row; v += blockDim.x) {
        const int col = v % f1_row, jj = (v / f1_row) % t.ny, cl = v / (f1_row * t.ny);
        const int64_t c = c0 + cl, y1 = yb + s2 * jj + e, x1 = x0 + col + e;
        float val = 0.f;
        if (c < g.C && y1 >= 0 && y1 < g.H && x1 >= 0 && x1 < g.W) val = to_float(f1b[c * plane + y1 * g.W + x1]);
        f1s[(cl * t.ny + jj) * t.f1_pitch + col] = val;
      }
      // Stage f2: row m holds f2 row yb + e + s2*(p0 + m), class column u holds x0 + q + e + s2*(u - R).
      for (int v = threadIdx.x; v < t.cc * rows2 * f2_row; v += blockDim.x) {
        const int col = v % f2_row, m = (v / f2_row) % rows2, cl = v / (f2_row * rows2);
        const int64_t c = c0 + cl, y2 = yb + e + int64_t(s2) * (p0 + m), x2 = int64_t(x0) + e + col - int64_t(s2) * g.R;
        float val = 0.f;
        if (c < g.C && y2 >= 0 && y2 < g.H && x2 >= 0 && x2 < g.W) val = to_float(f2b[c * plane + y2 * g.W + x2]);
        f2s[(cl * rows2 + m) * t.f2_pitch + col] = val;
      }
      __syncthreads();
      // class column u of class q sits at u*s2 + q
      const float* a_ptr = f1s + j * t.f1_pitch + xs * TX * s2 + q;
      const float* b_ptr = f2s + (j + pl) * t.f2_pitch + (xs * TX + ob * TO) * s2 + q;
      for (int cl = 0; cl < t.cc; ++cl) {
        float av[TX], bv[TX + TO - 1];
#pragma unroll
        for (int a = 0; a < TX; ++a) av[a] = a_ptr[a * s2];
#pragma unroll
        for (int w = 0; w < TX + TO - 1; ++w) bv[w] = b_ptr[w * s2];
#pragma unroll
        for (int a = 0; a < TX; ++a)
#pragma unroll
          for (int o = 0; o < TO; ++o) acc[a][o] = fmaf(av[a], bv[a + o], acc[a][o]);
        a_ptr += t.ny * t.f1_pitch;
        b_ptr += rows2 * t.f2_pitch;
      }
    }

    const int p = p0 + pl;
    const int64_t yo = yb + int64_t(s2) * j;
    if (p <= g.R && yo < g.Ho) {
#pragma unroll
      for (int o = 0; o < TO; ++o) {
        const int oi = ob * TO + o;  // o + R
        if (oi >= g.D) continue;
        scalar_t* out_row = out + ((b * g.D * g.D + int64_t(p + g.R) * g.D + oi) * g.Ho + yo) * g.Wo;
#pragma unroll
        for (int a = 0; a < TX; ++a) {
          const int64_t x = x0 + q + int64_t(s2) * (xs * TX + a);
          if (x < g.Wo) out_row[x] = static_cast<scalar_t>(acc[a][o] * scale);
        }
      }
    }
  }
}

// With s2 = 2 and TX = 4 the threads of one warp read bank sets {0,1,8,9,16,17,24,25} + (offset of their row or
// o-block); a pitch of 2 (mod 8) puts neighbouring rows / channels on the free banks.
int pad_pitch(int n) { return n + ((10 - n % 8) % 8); }

int pick_to(int D) {
  if (D == 1) return 1;
  if (D % 7 == 0) return 7;
  if (D % 5 == 0) return 5;
  if (D % 3 == 0) return 3;
  return 7;  // D prime > 7: the last o-block is partly masked
}

// Returns false when no tile fits (huge s2 or D); the caller then uses the generic kernel.
bool plan_forward(const Geometry& g, int TO, ForwardTiling& t) {
  const int TX = forward_tx(TO);
  const int64_t class_w = ceil_div(g.Wo, g.s2), class_h = ceil_div(g.Ho, g.s2);
  t.nxs = static_cast<int>(std::clamp<int64_t>(ceil_div(class_w, TX), 1, 4));
  t.txn = t.nxs * TX;
  t.nob = static_cast<int>(ceil_div(g.D, TO));
  t.uw = t.txn + t.nob * TO - 1;
  const int64_t base = int64_t(t.nxs) * g.s2 * t.nob;
  if (base > kMaxThreads) return false;
  double best = 0;
  bool found = false;
  for (int np = 1; np <= g.D; ++np) {
    for (int ny = 1; ny <= 8 && ny <= class_h; ++ny) {
      const int64_t threads = base * np * ny;
      if (threads > kMaxThreads) break;
      const int64_t per_channel = int64_t(ny) * pad_pitch(g.s2 * t.txn) + int64_t(ny + np - 1) * pad_pitch(g.s2 * t.uw);
      const size_t one = size_t(per_channel) * sizeof(float);
      if (one > kForwardSmemBytes) continue;
      // waste of masked p rows and y rows, plus the L2 loads per FMA of one stage, plus a penalty for small blocks
      const double waste = double(ceil_div(g.D, np) * np) / g.D * double(ceil_div(class_h, ny) * ny) / class_h;
      const double fmas = double(ny) * np * g.s2 * t.txn * t.nob * TO;
      const double cost = waste * (1.0 + 8.0 * per_channel / fmas) * (threads < 128 ? 1.25 : 1.0);
      if (!found || cost < best) {
        found = true;
        best = cost;
        t.np = np;
        t.ny = ny;
      }
    }
  }
  if (!found) return false;
  t.f1_pitch = pad_pitch(g.s2 * t.txn);
  t.f2_pitch = pad_pitch(g.s2 * t.uw);
  const int64_t per_channel = int64_t(t.ny) * t.f1_pitch + int64_t(t.ny + t.np - 1) * t.f2_pitch;
  t.cc = static_cast<int>(std::clamp<int64_t>(kForwardSmemBytes / (per_channel * sizeof(float)), 1, 32));
  t.cc = static_cast<int>(std::min<int64_t>(t.cc, g.C));
  t.smem = size_t(t.cc) * per_channel * sizeof(float);
  t.threads = static_cast<int>(base * t.np * t.ny);
  t.n_xtiles = ceil_div(g.Wo, int64_t(g.s2) * t.txn);
  t.n_ptiles = ceil_div(g.D, t.np);
  t.n_ytiles = ceil_div(class_h, t.ny);
  t.blocks = g.B * g.s2 * t.n_ytiles * t.n_ptiles * t.n_xtiles;
  return true;
}

// ---- fast backward, k = 1, s1 = 1 -------------------------------------------------------------------------------
// Both gradients are band gathers over the D*D displacements (each element summed by one thread):
//   grad1[c, y, x] = sum_{p,o} g[(p,o), y-e, x-e]               * f2[c, y+p*s2, x+o*s2]
//   grad2[c, y, x] = sum_{p,o} g[(p,o), y-e-p*s2, x-e-o*s2]     * f1[c, y-p*s2, x-o*s2]
// Block: one input row y, input columns [x0, x0 + s2*txn), ct channels. For each p it stages the other input's row
// (ct channels x a class window of txn + nob*TO - 1) and the D x (s2*txn) slice of g that meets it. Thread: one
// class q, TX columns x TC channels; per o-block it keeps TO x TX g values in registers and, per channel, a
// TX+TO-1 window of the other input. Bound: shared loads (~2 FFMA per LDS) and L2 reads of the other input's row,
// which is re-read for every (y, p) pair (no reuse across rows yet).
constexpr int kBwdTX = 4;
constexpr int kBwdTC = 8;

struct BackwardTiling {
  int nxs, txn, nob, uw, ncg, ct, threads;
  int f_pitch, g_pitch;  // shared row pitches (floats)
  int64_t n_xtiles, n_ctiles, blocks;
  size_t smem;
};

template <typename scalar_t, int TO, bool kGrad2>
__global__ void __launch_bounds__(kMaxThreads)
correlation_backward_k1(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ other,
                        scalar_t* __restrict__ out, Geometry g, BackwardTiling t) {
  constexpr int TX = kBwdTX, TC = kBwdTC;
  extern __shared__ float smem[];
  const int s2 = g.s2, e = g.d - g.P;
  const int f_row = s2 * t.uw, g_row = s2 * t.txn, n_oi = t.nob * TO;
  float* fs = smem;                      // [ct][f_pitch]: columns in global order
  float* gs = smem + t.ct * t.f_pitch;   // [nob*TO][g_pitch]
  const int xs = threadIdx.x % t.nxs;
  const int q = (threadIdx.x / t.nxs) % s2;
  const int cg = threadIdx.x / (t.nxs * s2);
  // class column u of the staged row is input column x0 + q + s2*(u - u0)
  const int u0 = kGrad2 ? n_oi - 1 - g.R : g.R;
  const int64_t plane = g.H * g.W, DD = int64_t(g.D) * g.D;
  const float scale = g.inv_C;
  const int64_t total = g.B * g.H * t.n_ctiles * t.n_xtiles;

  for (int64_t bid = blockIdx.x; bid < total; bid += gridDim.x) {
    int64_t r2 = bid;
    const int xt = int(r2 % t.n_xtiles); r2 /= t.n_xtiles;
    const int ctile = int(r2 % t.n_ctiles); r2 /= t.n_ctiles;
    const int y = int(r2 % g.H);
    const int64_t b = r2 / g.H;
    const int x0 = xt * s2 * t.txn;
    const int c0 = ctile * t.ct;
    const scalar_t* other_b = other + b * g.C * plane;
    const scalar_t* grad_b = grad + b * DD * g.Ho * g.Wo;

    float acc[TC][TX];
#pragma unroll
    for (int i = 0; i < TC; ++i)
#pragma unroll
      for (int a = 0; a < TX; ++a) acc[i][a] = 0.f;

    for (int p = -g.R; p <= g.R; ++p) {
      const int64_t y_other = kGrad2 ? int64_t(y) - int64_t(p) * s2 : int64_t(y) + int64_t(p) * s2;
      const int64_t y_grad = (kGrad2 ? y_other : int64_t(y)) - e;
      // block-uniform: every thread skips together, so the barriers below stay matched
      if (y_other < 0 || y_other >= g.H || y_grad < 0 || y_grad >= g.Ho) continue;
      __syncthreads();  // the previous p's stage is consumed
      for (int v = threadIdx.x; v < t.ct * f_row; v += blockDim.x) {
        const int col = v % f_row, cl = v / f_row;
        const int64_t c = c0 + cl, xf = int64_t(x0) + col - int64_t(s2) * u0;
        float val = 0.f;
        if (c < g.C && xf >= 0 && xf < g.W) val = to_float(other_b[c * plane + y_other * g.W + xf]);
        fs[cl * t.f_pitch + col] = val;
      }
      const scalar_t* grad_p = grad_b + int64_t(p + g.R) * g.D * g.Ho * g.Wo + y_grad * g.Wo;
      for (int v = threadIdx.x; v < n_oi * g_row; v += blockDim.x) {
        const int col = v % g_row, oi = v / g_row;
        const int64_t x = int64_t(x0) + col;
        const int64_t xg = (kGrad2 ? x - int64_t(oi - g.R) * s2 : x) - e;
        float val = 0.f;
        if (oi < g.D && x < g.W && xg >= 0 && xg < g.Wo) val = to_float(grad_p[int64_t(oi) * g.Ho * g.Wo + xg]);
        gs[oi * t.g_pitch + col] = val;
      }
      __syncthreads();
      for (int ob = 0; ob < t.nob; ++ob) {
        float gv[TO][TX];
        // class column u of class q sits at u*s2 + q
        const float* g_ptr = gs + (ob * TO) * t.g_pitch + xs * TX * s2 + q;
#pragma unroll
        for (int o = 0; o < TO; ++o)
#pragma unroll
          for (int a = 0; a < TX; ++a) gv[o][a] = g_ptr[o * t.g_pitch + a * s2];
        // grad1: window w = a + o (f2 column x + o*s2); grad2: w = a + TO-1 - o (f1 column x - o*s2).
        // Channel i of this thread is cg + ncg*i, so the channel groups of a warp fall on different banks.
        const float* f_ptr = fs + cg * t.f_pitch + (xs * TX + (kGrad2 ? (t.nob - 1 - ob) : ob) * TO) * s2 + q;
#pragma unroll
        for (int i = 0; i < TC; ++i) {
          float wv[TX + TO - 1];
#pragma unroll
          for (int w = 0; w < TX + TO - 1; ++w) wv[w] = f_ptr[i * t.ncg * t.f_pitch + w * s2];
#pragma unroll
          for (int o = 0; o < TO; ++o)
#pragma unroll
            for (int a = 0; a < TX; ++a)
              acc[i][a] = fmaf(gv[o][a], wv[kGrad2 ? a + TO - 1 - o : a + o], acc[i][a]);
        }
      }
    }

#pragma unroll
    for (int i = 0; i < TC; ++i) {
      const int64_t c = c0 + cg + int64_t(t.ncg) * i;
      if (c >= g.C) continue;
      scalar_t* out_row = out + (b * g.C + c) * plane + int64_t(y) * g.W;
#pragma unroll
      for (int a = 0; a < TX; ++a) {
        const int64_t x = x0 + q + int64_t(s2) * (xs * TX + a);
        if (x < g.W) out_row[x] = static_cast<scalar_t>(acc[i][a] * scale);
      }
    }
  }
}

bool plan_backward(const Geometry& g, int TO, BackwardTiling& t) {
  const int64_t class_w = ceil_div(g.W, g.s2);
  t.nxs = static_cast<int>(std::clamp<int64_t>(ceil_div(class_w, kBwdTX), 1, 4));
  t.txn = t.nxs * kBwdTX;
  t.nob = static_cast<int>(ceil_div(g.D, TO));
  t.uw = t.txn + t.nob * TO - 1;
  const int64_t base = int64_t(t.nxs) * g.s2;
  if (base > kMaxThreads) return false;
  t.f_pitch = pad_pitch(g.s2 * t.uw);
  t.g_pitch = pad_pitch(g.s2 * t.txn);
  const size_t g_bytes = size_t(t.nob) * TO * t.g_pitch * sizeof(float);
  const size_t f_bytes_per_channel = size_t(t.f_pitch) * sizeof(float);
  int64_t ncg = std::min<int64_t>(ceil_div(g.C, kBwdTC), kMaxThreads / base);
  while (ncg > 0 && g_bytes + size_t(ncg) * kBwdTC * f_bytes_per_channel > kBackwardSmemBytes) --ncg;
  if (ncg == 0) return false;
  t.ncg = static_cast<int>(ncg);
  t.ct = t.ncg * kBwdTC;
  t.threads = static_cast<int>(base * ncg);
  t.smem = g_bytes + size_t(t.ct) * f_bytes_per_channel;
  t.n_xtiles = ceil_div(g.W, int64_t(g.s2) * t.txn);
  t.n_ctiles = ceil_div(g.C, t.ct);
  t.blocks = g.B * g.H * t.n_ctiles * t.n_xtiles;
  return true;
}

// ---- tensor-core path (channels-last, sm_80+) -------------------------------------------------------------------
#include "correlation_mma.cuh"

// ---- channels-last copy of NCHW inputs for that path ----------------------------------------------------------
#include "correlation_layout.cuh"

// ---- host ----------------------------------------------------------------------------------------------------

template <int TO, typename scalar_t>
void launch_forward_k1(const at::Tensor& f1, const at::Tensor& f2, at::Tensor& out, const Geometry& g,
                       const ForwardTiling& t, cudaStream_t stream) {
  correlation_forward_k1<scalar_t, TO><<<grid_for(t.blocks), t.threads, t.smem, stream>>>(
      f1.const_data_ptr<scalar_t>(), f2.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(), g, t);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <int TO, typename scalar_t>
void launch_backward_k1(const at::Tensor& grad, const at::Tensor& f1, const at::Tensor& f2, at::Tensor& grad1,
                        at::Tensor& grad2, const Geometry& g, const BackwardTiling& t, cudaStream_t stream) {
  correlation_backward_k1<scalar_t, TO, false><<<grid_for(t.blocks), t.threads, t.smem, stream>>>(
      grad.const_data_ptr<scalar_t>(), f2.const_data_ptr<scalar_t>(), grad1.mutable_data_ptr<scalar_t>(), g, t);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  correlation_backward_k1<scalar_t, TO, true><<<grid_for(t.blocks), t.threads, t.smem, stream>>>(
      grad.const_data_ptr<scalar_t>(), f1.const_data_ptr<scalar_t>(), grad2.mutable_data_ptr<scalar_t>(), g, t);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// DISTANCENET_OPS_CUDA_LAYOUT=nchw keeps every call on the NCHW kernels (FFMA band or generic), for comparisons
// and to reproduce what sm_75 runs; unset (or nhwc), the channels-last tensor-core kernels take the calls they
// apply to. Read on every call, so one process can time both.
bool nhwc_enabled() {
  const char* value = std::getenv("DISTANCENET_OPS_CUDA_LAYOUT");
  return value == nullptr || std::strcmp(value, "nchw") != 0;
}

// Whether the two-valued environment knob `name` selects `other`: false when unset or `default_value`; any other
// value is an error naming both. Read on every call, so one process can time both settings.
bool knob_selects(const char* name, const char* default_value, const char* other) {
  const char* value = std::getenv(name);
  if (value == nullptr || std::strcmp(value, default_value) == 0) return false;
  TORCH_CHECK(std::strcmp(value, other) == 0, name, " must be ", default_value, " or ", other, ", got '", value, "'");
  return true;
}

// DISTANCENET_OPS_CUDA_FORWARD_TILE picks the channels-last forward's tile (see ForwardTile in correlation_mma.cuh):
// 1x3 (one output row and three displacements a block), 1x3r168 (the same with room for 168 registers instead of
// 128), 2x3 / 2x2 (two output rows, three or two displacements), 2x3r168 (two rows at 168 registers, two blocks per
// SM), 1x3s3 (the one-row tile with three stages; these two in swizzled 64-byte stages) and, with the mma roles
// swapped, 1x3w and 2x3r168w. Unset, the call takes 2x3r168w where two of its blocks fit one SM and 1x3 elsewhere
// (default_forward_tiling). nullopt: unset.
std::optional<ForwardTile> forward_tile_knob() {
  const char* value = std::getenv("DISTANCENET_OPS_CUDA_FORWARD_TILE");
  if (value == nullptr) return std::nullopt;
  if (std::strcmp(value, "1x3") == 0) return kForwardTile;
  if (std::strcmp(value, "1x3r168") == 0) return kForwardTileRoomy;
  if (std::strcmp(value, "2x3") == 0) return kForwardTileWide;
  if (std::strcmp(value, "2x3r168") == 0) return kForwardTileWideRoomy;
  if (std::strcmp(value, "1x3s3") == 0) return kForwardTileDeep;
  if (std::strcmp(value, "1x3w") == 0) return kForwardTileSwapped;
  if (std::strcmp(value, "2x3r168w") == 0) return kForwardTileWideSwapped;
  TORCH_CHECK(std::strcmp(value, "2x2") == 0, "DISTANCENET_OPS_CUDA_FORWARD_TILE must be 1x3, 1x3r168, 2x3, 2x2, "
              "2x3r168, 1x3s3, 1x3w or 2x3r168w, got '", value, "'");
  return kForwardTileSquare;
}

// Whether the shared memory of two blocks of `smem` dynamic bytes each (and the per-block reserve) fits one SM of
// t's device.
bool two_blocks_fit_shared_memory(const at::Tensor& t, size_t smem) {
  const cudaDeviceProp* prop = at::cuda::getDeviceProperties(t.device().index());
  return 2 * (smem + prop->reservedSharedMemPerBlock) <= prop->sharedMemPerMultiprocessor;
}

// Whether two blocks of a planned forward with a register cap fit one SM, in shared memory and in registers (a
// 168-register tile is only worth its 27 % fewer staged bytes a pair at two blocks per SM: one block of 2 x 3 was
// slower than two of 1 x 3 on the H100).
bool two_blocks_per_sm(const at::Tensor& t, const NhwcForwardTiling& tiling) {
  TORCH_INTERNAL_ASSERT(tiling.tile.maxnreg > 0, "two_blocks_per_sm counts the registers of a capped tile");
  const cudaDeviceProp* prop = at::cuda::getDeviceProperties(t.device().index());
  const int64_t registers = int64_t(tiling.tile.maxnreg) * tiling.threads;
  return two_blocks_fit_shared_memory(t, tiling.smem) && 2 * registers <= prop->regsPerMultiprocessor;
}

// The default forward tiling: 2x3r168w where two of its blocks fit one SM (sm_90: 2 x 101 KB at FlowNetC; on the
// H200 at FlowNetC, batch 36, float32 1.62 vs 1.78 ms and bfloat16 0.853 vs 0.907 ms for 1x3, notes v3.7), else
// 1x3 (sm_80's 164 KB a SM and sm_86/89's 99 KB a block hold one block of 2x3r168w at most). R 13-20 (NT = 7):
// kForwardTileWideBand, the one tiling instantiated there.
bool default_forward_tiling(const Geometry& g, int NT, const at::Tensor& input1, bool tma, NhwcForwardTiling& t) {
  const size_t element_size = input1.element_size(), smem_limit = block_smem_limit(input1);
  if (NT == 7) return plan_forward_mma_nhwc(g, NT, kForwardTileWideBand, element_size, smem_limit, tma, t);
  if (plan_forward_mma_nhwc(g, NT, kForwardTileWideSwapped, element_size, smem_limit, tma, t) &&
      two_blocks_per_sm(input1, t)) {
    return true;
  }
  return plan_forward_mma_nhwc(g, NT, kForwardTile, element_size, smem_limit, tma, t);
}

// DISTANCENET_OPS_CUDA_FORWARD_COPY: how the channels-last forward stages its inputs on sm_90+ (tiles with 64-byte
// swizzled stages, 2x3r168w by default): "tma" (the default there), the tensor copy engine, one copy a staged row,
// or "cp.async", a 16-byte copy a chunk from every thread through the pixel table (what sm_80-89 and the tiles
// without swizzled stages always run). The H100 run of 02430d2 timed tma at 0.81x cp.async's forward in every
// case (float32 1.017 vs 1.257 ms, bfloat16 0.421 vs 0.517 ms at FlowNetC, batch 36) with outputs identical bit for
// bit (tests/test_correlation_cuda.py). Read on every call, so one process can time both.
bool forward_copy_tma(const at::Tensor& input1) {
  const bool tma = !knob_selects("DISTANCENET_OPS_CUDA_FORWARD_COPY", "tma", "cp.async");
  return tma && at::cuda::getDeviceProperties(input1.device().index())->major >= 9 && tensor_maps_available();
}

// DISTANCENET_OPS_CUDA_BACKWARD_CB: the gradient channels of a channels-last backward block. Unset (or auto), in the
// swapped backward (the default) 128 in 16-bit, 64 in float32, which the knob does not change (plan_backward_swapped);
// in the band kernel 256
// in two channel groups where C > 128 and its stages fit a block (16-bit at FlowNetC: each row's bands are filled
// once for all 256 channels instead of twice; the H100, v50, at batch 36: bfloat16 1.638 against 1.876 ms), unless
// its blocks would leave more than half the SMs idle (plan_backward_nhwc), else 128. 128, 256 (falling back to 128
// where its stages do not fit) or 64 (64 channels and two input rows per block, the default until the H100 timed it
// against 128) force it. Returns 0 for auto.
int backward_channels_per_block() {
  const char* value = std::getenv("DISTANCENET_OPS_CUDA_BACKWARD_CB");
  if (value == nullptr || std::strcmp(value, "auto") == 0) return 0;
  if (std::strcmp(value, "128") == 0) return kNhwcBwdCB;
  if (std::strcmp(value, "256") == 0) return kNhwcBwdCBWide;
  TORCH_CHECK(std::strcmp(value, "64") == 0, "DISTANCENET_OPS_CUDA_BACKWARD_CB must be auto, 128, 64 or 256, got '",
              value, "'");
  return kNhwcBwdCBNarrow;
}

// DISTANCENET_OPS_CUDA_BACKWARD_GROUPS: the channel groups of the channels-last backward (NG in
// correlation_mma.cuh). Unset (or auto): two where one block of one group fills the SM's shared memory (float32 at
// FlowNetC), else one (bfloat16 and float16 there: two blocks of six warps share an SM). 1 or 2 force it (2 falls
// back to 1 where a block of two groups would pass kNhwcBwdGroupedThreads threads). Read on every call.
std::optional<int> backward_groups_knob() {
  const char* value = std::getenv("DISTANCENET_OPS_CUDA_BACKWARD_GROUPS");
  if (value == nullptr || std::strcmp(value, "auto") == 0) return std::nullopt;
  if (std::strcmp(value, "1") == 0) return 1;
  TORCH_CHECK(std::strcmp(value, "2") == 0, "DISTANCENET_OPS_CUDA_BACKWARD_GROUPS must be auto, 1 or 2, got '",
              value, "'");
  return 2;
}

// The channels-last backward's tiling: CB and the channel groups from their knobs or by the rules above.
bool plan_backward_nhwc(const Geometry& g, int KS, const at::Tensor& input1, NhwcBackwardTiling& t) {
  const std::optional<int> forced_groups = backward_groups_knob();
  const int forced_channels = backward_channels_per_block();
  int CB = forced_channels;
  if (CB == 0) CB = g.C > kNhwcBwdCB && forced_groups.value_or(2) == 2 ? kNhwcBwdCBWide : kNhwcBwdCB;
  const size_t element_size = input1.element_size(), smem_limit = block_smem_limit(input1);
  if (CB == kNhwcBwdCBWide) {
    if (plan_backward_mma_nhwc(g, KS, CB, 2, element_size, smem_limit, t)) {
      // A grid of 256-channel blocks that leaves more than half the SMs idle (FlowNetC at batches 1 and 2: 32 and
      // 64 blocks) runs 128 channels in two groups instead, twice the blocks of the same warps. The H100 (v86,
      // bfloat16, as CUDA graphs): batch 1 0.127 against 0.165 ms, batch 2 0.133 against 0.170; at batch 4 (128
      // blocks) 256 channels stay ahead, 0.182 against 0.263.
      const int sms = at::cuda::getDeviceProperties(input1.device().index())->multiProcessorCount;
      NhwcBackwardTiling narrower;
      if (forced_channels == 0 && 2 * t.blocks <= sms &&
          plan_backward_mma_nhwc(g, KS, kNhwcBwdCB, 2, element_size, smem_limit, narrower)) {
        t = narrower;
      }
      return true;
    }
    CB = kNhwcBwdCB;
  }
  if (!plan_backward_mma_nhwc(g, KS, CB, 1, element_size, smem_limit, t)) return false;
  const int groups = forced_groups ? *forced_groups : two_blocks_fit_shared_memory(input1, t.smem) ? 1 : 2;
  NhwcBackwardTiling grouped;
  if (groups == 2 && plan_backward_mma_nhwc(g, KS, CB, 2, element_size, smem_limit, grouped)) t = grouped;
  return true;
}

// The channels-last copies of NCHW inputs: correlation_layout.cuh's tiled copy (the default since the H200 timed
// it, notes v3.9), or ATen's contiguous(ChannelsLast) under DISTANCENET_OPS_CUDA_TRANSPOSE=aten.
bool tiled_transpose() { return !knob_selects("DISTANCENET_OPS_CUDA_TRANSPOSE", "tiled", "aten"); }

// The tiles of x's images as the copy kernel walks them: C channels and HW pixels an image.
struct LayoutTiles {
  int64_t C, HW, c_tiles, p_tiles, tiles;
};

template <typename T, int VEC_IN, int VEC_OUT>
void launch_channels_last_copy(const at::Tensor& x, at::Tensor& out, const LayoutTiles& t, cudaStream_t stream) {
  correlation_channels_last_copy<T, VEC_IN, VEC_OUT><<<grid_for(t.tiles), kLayoutThreads, 0, stream>>>(
      static_cast<const T*>(x.const_data_ptr()), static_cast<T*>(out.mutable_data_ptr()), t.C, t.HW, t.c_tiles,
      t.p_tiles, t.tiles);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T>
void channels_last_copy_as(const at::Tensor& x, at::Tensor& out, cudaStream_t stream) {
  constexpr int kVec = 16 / sizeof(T);
  LayoutTiles t;
  t.C = x.size(1);
  t.HW = x.size(2) * x.size(3);
  t.c_tiles = ceil_div(t.C, kLayoutTile);
  t.p_tiles = ceil_div(t.HW, kLayoutTile);
  t.tiles = x.size(0) * t.c_tiles * t.p_tiles;
  const bool vector_reads = t.HW % kVec == 0 && reinterpret_cast<uintptr_t>(x.const_data_ptr()) % 16 == 0;
  const bool vector_writes = t.C % kVec == 0;
  if (vector_reads && vector_writes) launch_channels_last_copy<T, kVec, kVec>(x, out, t, stream);
  else if (vector_reads) launch_channels_last_copy<T, kVec, 1>(x, out, t, stream);
  else if (vector_writes) launch_channels_last_copy<T, 1, kVec>(x, out, t, stream);
  else launch_channels_last_copy<T, 1, 1>(x, out, t, stream);
}

// x in channels-last layout, as the tensor-core kernels read it: x itself where it already is, the tiled copy of
// a non-empty NCHW-contiguous x of 16- or 32-bit elements (unless DISTANCENET_OPS_CUDA_TRANSPOSE=aten), ATen's
// copy of anything else (slices, other strides).
at::Tensor channels_last(const at::Tensor& x, cudaStream_t stream) {
  if (x.is_contiguous(at::MemoryFormat::ChannelsLast)) return x;
  const size_t element_size = x.element_size();
  if (!tiled_transpose() || !x.is_contiguous() || x.numel() == 0 || (element_size != 2 && element_size != 4)) {
    return x.contiguous(at::MemoryFormat::ChannelsLast);
  }
  auto out = at::empty_like(x, at::MemoryFormat::ChannelsLast);
  if (element_size == 2) channels_last_copy_as<uint16_t>(x, out, stream);
  else channels_last_copy_as<uint32_t>(x, out, stream);
  return out;
}

// grad_out as the swapped copy-engine backward's band boxes read it (encode_band_map): grad itself where x is
// contiguous, every other stride a positive whole number of 16 bytes and the data 16-byte aligned (an NCHW-contiguous
// grad_out whose rows are whole 16 bytes), else a copy into rows padded to 16 bytes (expanded, sliced or
// channels-last grad_out, or odd widths).
at::Tensor band_rows(const at::Tensor& grad) {
  const int64_t es = grad.element_size();
  bool fits = grad.stride(3) == 1 && reinterpret_cast<uintptr_t>(grad.const_data_ptr()) % 16 == 0;
  for (int d = 0; d < 3; ++d) fits = fits && grad.stride(d) > 0 && grad.stride(d) * es % 16 == 0;
  if (fits) return grad;
  const int64_t chunk = 16 / es, width = grad.size(3);
  auto rows = at::empty({grad.size(0), grad.size(1), grad.size(2), ceil_div(width, chunk) * chunk}, grad.options());
  return rows.narrow(3, 0, width).copy_(grad);
}

// Whether the channels-last tensor-core kernels may take this call (each also needs its tiling to fit). C must be
// whole 16-byte chunks, checked here so that no channels-last copy is made only to be thrown away.
bool nhwc_applies(const at::Tensor& input1, const Geometry& g) {
  return g.k == 1 && g.s1 == 1 && input1.scalar_type() != at::kDouble &&
         g.C % (16 / static_cast<int64_t>(input1.element_size())) == 0 && device_has_mma(input1) && nhwc_enabled();
}

// The channels-last tensor-core forward, if it takes this call.
bool forward_nhwc(const at::Tensor& input1, const at::Tensor& input2, at::Tensor& out, const Geometry& g,
                  cudaStream_t stream) {
  if (!nhwc_applies(input1, g)) return false;
  const bool tma = forward_copy_tma(input1);
  const size_t element_size = input1.element_size(), smem_limit = block_smem_limit(input1);
  // (NT, tiling) of each launch: one but for bands past R = 20, so no heap allocation on FlowNetC's call
  c10::SmallVector<std::pair<int, NhwcForwardTiling>, 1> launches;
  if (const int NT = mma_forward_nt(g); NT > 0) {
    NhwcForwardTiling t;
    const std::optional<ForwardTile> tile = forward_tile_knob();
    const bool planned = tile ? plan_forward_mma_nhwc(g, NT, *tile, element_size, smem_limit, tma, t)
                              : default_forward_tiling(g, NT, input1, tma, t);
    if (!planned) return false;
    launches.emplace_back(NT, t);
  } else {
    // A band wider than NT = 7 (R > 20): launches over equal parts of at most kForwardMaxBand horizontal
    // displacements, each staging its own f2 window, in kForwardTileWideBand (the tile knob is not asked). The H100
    // (v83, 8 x 128 x 64 x 96, R = 24, bfloat16) timed it at 0.779 ms against the FFMA kernel's 6.41.
    // (Equal to within one, so that no part is narrow: each is 21-41 wide, NT 5 or 7. The first version took parts of
    // ceil(D / parts) and the rest as the last, which left it a few displacements wide past R = 1000.)
    const int parts = int(ceil_div(g.D, kForwardMaxBand)), narrow = g.D / parts, wide_parts = g.D % parts;
    for (int part = 0, o_first = 0; part < parts; ++part) {
      const int dh = narrow + (part < wide_parts ? 1 : 0), NT = mma_forward_nt(dh);
      NhwcForwardTiling t;
      if (!plan_forward_mma_nhwc(g, NT, kForwardTileWideBand, element_size, smem_limit, tma, t, o_first, dh)) {
        return false;
      }
      launches.emplace_back(NT, t);
      o_first += dh;
    }
  }
  // one transposing copy for NCHW inputs (none for channels-last ones)
  const auto f1 = channels_last(input1, stream);
  const auto f2 = channels_last(input2, stream);
  if (!nhwc_chunks_aligned(f1, f2)) return false;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, f1.scalar_type(), "correlation_cuda_nhwc", [&] {
    if constexpr (!std::is_same_v<scalar_t, double>) {
      for (const auto& [NT, t] : launches) {
        if (t.dh < g.D) {
          if (NT == 5) launch_forward_mma_nhwc_planned<5, true, scalar_t>(f1, f2, out, g, t, stream);
          else launch_forward_mma_nhwc_planned<7, true, scalar_t>(f1, f2, out, g, t, stream);
        } else if (NT == 3) {
          launch_forward_mma_nhwc_planned<3, false, scalar_t>(f1, f2, out, g, t, stream);
        } else if (NT == 5) {
          launch_forward_mma_nhwc_planned<5, false, scalar_t>(f1, f2, out, g, t, stream);
        } else {
          launch_forward_mma_nhwc_planned<7, false, scalar_t>(f1, f2, out, g, t, stream);
        }
      }
    }
  });
  return true;
}

// DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS: which channels-last backward runs: "swapped" (the default,
// correlation_backward_swapped_nhwc: the other input the A operand, the band loaded from grad_out into B
// fragments; R <= 20) or "band" (correlation_backward_mma_nhwc: the band of grad_out the A operand, filled in
// shared memory). The H200 at FlowNetC, batch 36, as CUDA graphs (v89): bfloat16 0.964 ms against 1.547, float16
// the same. Read on every call.
bool backward_band_operands() { return knob_selects("DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS", "swapped", "band"); }

// DISTANCENET_OPS_CUDA_BACKWARD_NTILES: the swapped backward's n-tiles of 8 output units a warp, 2 or 3; unset (or
// auto), whichever pads a class row less (3 on a tie). 0 for auto.
int swapped_backward_ntiles() {
  const char* value = std::getenv("DISTANCENET_OPS_CUDA_BACKWARD_NTILES");
  if (value == nullptr || std::strcmp(value, "auto") == 0) return 0;
  if (std::strcmp(value, "2") == 0) return 2;
  TORCH_CHECK(std::strcmp(value, "3") == 0, "DISTANCENET_OPS_CUDA_BACKWARD_NTILES must be auto, 2 or 3, got '",
              value, "'");
  return 3;
}

// DISTANCENET_OPS_CUDA_BACKWARD_COPY: what the swapped backward copies by the tensor copy engine on sm_90+. "tma"
// (the default there): 16-bit, the other input's rows (s2 x CB / 64 boxes a walked row from one thread) and grad_out's
// band from its NCHW rows; float32, the band only (its rows staged by cp.async). "cp.async": the rows by 16-byte
// copies from every thread through the window table, the band by global loads from a channels-last copy of grad_out
// (what sm_80-89 and the band kernel always run). The H200 at FlowNetC, bfloat16, batch 36, as CUDA graphs: the rows
// by it 0.671 against 0.919 ms (v97), and the band by it too 0.483 against 0.671 (v104); gradients identical bit for
// bit. Read on every call, so one process can time both.
bool backward_copy_tma(const at::Tensor& input1) {
  const bool tma = !knob_selects("DISTANCENET_OPS_CUDA_BACKWARD_COPY", "tma", "cp.async");
  return tma && at::cuda::getDeviceProperties(input1.device().index())->major >= 9 && tensor_maps_available();
}

// The swapped backward's tiling. 16-bit: 128 channels a block by default (two blocks of 78 KB an SM at FlowNetC;
// v89 on the H200, bfloat16, batch 36: 0.964 ms against 1.077 for 256 channels, one block an SM), or as
// DISTANCENET_OPS_CUDA_BACKWARD_CB forces it: 256, falling back to 128 where that block does not fit (as in the
// band kernel), 128, or 64, which only the band kernel has (false: it takes the call). float32: 64 channels a block
// always (kSwappedCBFloat; the knob is the band kernel's there).
bool plan_backward_swapped(const Geometry& g, const at::Tensor& input1, NhwcSwappedTiling& t) {
  (void)backward_groups_knob();  // the band kernel's knob, checked even where this kernel takes the call
  const int forced_channels = backward_channels_per_block(), ntiles = swapped_backward_ntiles();
  const bool tma = backward_copy_tma(input1);
  const size_t element_size = input1.element_size(), smem_limit = block_smem_limit(input1);
  if (element_size == 4) {
    return plan_backward_swapped_nhwc(g, kSwappedCBFloat, ntiles, element_size, smem_limit, tma, t);
  }
  if (forced_channels == kNhwcBwdCBNarrow) return false;
  if (forced_channels == kNhwcBwdCBWide &&
      plan_backward_swapped_nhwc(g, kNhwcBwdCBWide, ntiles, element_size, smem_limit, tma, t)) {
    return true;
  }
  return plan_backward_swapped_nhwc(g, kNhwcBwdCB, ntiles, element_size, smem_limit, tma, t);
}

// The channels-last tensor-core backward, if it takes this call.
bool backward_nhwc(const at::Tensor& grad_output, const at::Tensor& input1, const at::Tensor& input2,
                   at::Tensor& grad1, at::Tensor& grad2, const Geometry& g, cudaStream_t stream) {
  if (!nhwc_applies(input1, g)) return false;
  NhwcSwappedTiling swapped;
  const bool swap = !backward_band_operands() && plan_backward_swapped(g, input1, swapped);
  const int KS = mma_backward_ks(g);
  NhwcBackwardTiling t;
  if (!swap && !plan_backward_nhwc(g, KS, input1, t)) return false;
  const auto f1 = channels_last(input1, stream);
  const auto f2 = channels_last(input2, stream);
  if (!nhwc_chunks_aligned(f1, f2)) return false;
  // the D*D displacements of one output pixel contiguous: the band gathers read runs of D values; but the
  // copy-engine swapped kernels, whose band boxes read NCHW rows (a channels-last copy where they are refused)
  const auto grad = swap && swapped.tma ? band_rows(grad_output) : channels_last(grad_output, stream);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, f1.scalar_type(), "correlation_backward_cuda_nhwc", [&] {
    if constexpr (!std::is_same_v<scalar_t, double>) {
      if (swap) return launch_backward_swapped_nhwc_planned<scalar_t>(grad, f1, f2, grad1, grad2, g, swapped, stream);
      if (KS == 2) launch_backward_mma_nhwc_planned<2, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream);
      else if (KS == 3) launch_backward_mma_nhwc_planned<3, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream);
      else launch_backward_mma_nhwc_planned<4, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream);
    }
  });
  return true;
}

// DISTANCENET_OPS_CUDA_PATCH: how a call with k > 1 or s1 > 1 runs. Pooled: as the k = 1, s1 = 1 correlation over
// the window the patches cover, taken by whichever kernel above takes that, then a k x k, stride-s1 average pool.
// The op's patch sum is exactly that pool of per-pixel products, so the band kernels take every geometry, at the
// price of the full-resolution products (s1^2 a output pixel, against the generic kernels' k^2). Direct: the
// generic gather kernels. Unset (or auto): the backward pooled always (its generic kernel loops over all D^2 k^2
// terms of every input element), the forward pooled where s1 <= 2k. The H100 at batch 9, C = 256, 32 x 96, float32
// (v78): k = 3, s1 = 1 pooled forward 0.635 against 17.0 ms direct, backward 1.31 against 172 ms; k = 1, s1 = 2
// forward 0.313 against 0.783 ms. At 8 x 128 x 64 x 96, d = 4, s2 = 1 (v79): k = 1, s1 = 3 forward float32 0.114
// against 0.119 ms but bfloat16 0.158 against 0.105 (the pooled path runs 16-bit inputs in float32); k = 1, s1 = 4
// forward float32 0.111 against 0.078 ms, backward 0.501 against 4.55 ms. pool / direct force one for both passes.
// float64 always runs direct: no k = 1 band kernel takes float64.
bool patch_by_pool(const at::Tensor& input1, const Geometry& g, bool forward) {
  if ((g.k == 1 && g.s1 == 1) || input1.scalar_type() == at::kDouble) return false;
  const char* value = std::getenv("DISTANCENET_OPS_CUDA_PATCH");
  if (value == nullptr || std::strcmp(value, "auto") == 0) return !forward || g.s1 <= 2 * g.k;
  if (std::strcmp(value, "pool") == 0) return true;
  TORCH_CHECK(std::strcmp(value, "direct") == 0, "DISTANCENET_OPS_CUDA_PATCH must be auto, pool or direct, got '",
              value, "'");
  return false;
}

// The pooled path's operands: float32 for 16-bit inputs, so that each pixel's sum is rounded only once, after the
// pool has averaged it, as the generic kernels round. Products of 16-bit values are exact in float32 and in TF32.
at::Tensor pool_operand(const at::Tensor& x) { return x.element_size() == 2 ? x.to(at::kFloat) : x; }

// Height and width of the k = 1, s1 = 1 correlation whose pool gives g's output.
std::pair<int64_t, int64_t> full_resolution_size(const Geometry& g) {
  return {g.H + 2 * int64_t(g.P) - 2 * int64_t(g.d), g.W + 2 * int64_t(g.P) - 2 * int64_t(g.d)};
}

at::Tensor correlation_cuda(const at::Tensor& input1, const at::Tensor& input2, int64_t kernel_size,
                            int64_t max_displacement, int64_t stride1, int64_t stride2, int64_t padding);
std::tuple<at::Tensor, at::Tensor> correlation_backward_cuda(const at::Tensor& grad_output, const at::Tensor& input1,
                                                             const at::Tensor& input2, int64_t kernel_size,
                                                             int64_t max_displacement, int64_t stride1,
                                                             int64_t stride2, int64_t padding);

at::Tensor correlation_by_pool(const at::Tensor& input1, const at::Tensor& input2, const Geometry& g) {
  const at::Tensor full = correlation_cuda(pool_operand(input1), pool_operand(input2), 1, g.d, 1, g.s2, g.P);
  const at::Tensor out = at::avg_pool2d(full, {g.k, g.k}, {g.s1, g.s1});
  TORCH_INTERNAL_ASSERT(out.size(2) == g.Ho && out.size(3) == g.Wo, "correlation: the pooled output is ",
                        out.sizes(), ", expected ", g.Ho, "x", g.Wo);
  return out.to(input1.scalar_type()).contiguous();
}

std::tuple<at::Tensor, at::Tensor> correlation_backward_by_pool(const at::Tensor& grad_output,
                                                                const at::Tensor& input1, const at::Tensor& input2,
                                                                const Geometry& g) {
  const at::Tensor a = pool_operand(input1), b = pool_operand(input2);
  const auto [full_h, full_w] = full_resolution_size(g);
  // avg_pool2d_backward reads only the sizes of the pool's input; an allocation, never written or read
  const at::Tensor full_shaped = at::empty({g.B, int64_t(g.D) * g.D, full_h, full_w}, a.options());
  const at::Tensor grad_full = at::avg_pool2d_backward(grad_output.to(at::kFloat), full_shaped, {g.k, g.k},
                                                       {g.s1, g.s1}, {0, 0}, false, true, std::nullopt);
  auto [grad1, grad2] = correlation_backward_cuda(grad_full, a, b, 1, g.d, 1, g.s2, g.P);
  return {grad1.to(input1.scalar_type()), grad2.to(input1.scalar_type())};
}

constexpr int kGenericThreads = 256;

int64_t generic_blocks(int64_t n) { return std::min<int64_t>(ceil_div(n, kGenericThreads), int64_t(1) << 20); }

at::Tensor correlation_cuda(const at::Tensor& input1, const at::Tensor& input2, int64_t kernel_size,
                            int64_t max_displacement, int64_t stride1, int64_t stride2, int64_t padding) {
  const Geometry g = check_and_describe(input1, input2, kernel_size, max_displacement, stride1, stride2, padding);
  const c10::cuda::CUDAGuard guard(input1.device());
  // (before the allocation: the pooled path makes its own output)
  if (g.B * g.Ho * g.Wo > 0 && patch_by_pool(input1, g, true)) return correlation_by_pool(input1, input2, g);
  auto out = at::empty({g.B, int64_t(g.D) * g.D, g.Ho, g.Wo}, input1.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  const cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  if (forward_nhwc(input1, input2, out, g, stream)) return out;
  // The other kernels read NCHW; channels_last or sliced inputs get one contiguous copy (a no-op when already so).
  const auto f1 = input1.contiguous();
  const auto f2 = input2.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, f1.scalar_type(), "correlation_cuda", [&] {
    if constexpr (!std::is_same_v<scalar_t, double>) {
      if (g.k == 1 && g.s1 == 1) {
        const int TO = pick_to(g.D);
        ForwardTiling t;
        if (plan_forward(g, TO, t)) {
          switch (TO) {
            case 1: launch_forward_k1<1, scalar_t>(f1, f2, out, g, t, stream); return;
            case 3: launch_forward_k1<3, scalar_t>(f1, f2, out, g, t, stream); return;
            case 5: launch_forward_k1<5, scalar_t>(f1, f2, out, g, t, stream); return;
            default: launch_forward_k1<7, scalar_t>(f1, f2, out, g, t, stream); return;
          }
        }
      }
    }
    const int64_t n = out.numel();
    correlation_forward_generic<scalar_t><<<grid_for(generic_blocks(n)), kGenericThreads, 0, stream>>>(
        f1.const_data_ptr<scalar_t>(), f2.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(), g, n);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> correlation_backward_cuda(const at::Tensor& grad_output, const at::Tensor& input1,
                                                             const at::Tensor& input2, int64_t kernel_size,
                                                             int64_t max_displacement, int64_t stride1,
                                                             int64_t stride2, int64_t padding) {
  const Geometry g = check_and_describe(input1, input2, kernel_size, max_displacement, stride1, stride2, padding);
  TORCH_CHECK(grad_output.defined() && grad_output.device() == input1.device(),
              "correlation_backward: grad_output must be on the inputs' device ", input1.device());
  TORCH_CHECK(grad_output.scalar_type() == input1.scalar_type(),
              "correlation_backward: grad_output must have the inputs' dtype ", input1.scalar_type(), ", got ",
              grad_output.scalar_type());
  const std::vector<int64_t> expected{g.B, int64_t(g.D) * g.D, g.Ho, g.Wo};
  TORCH_CHECK(grad_output.sizes() == at::IntArrayRef(expected), "correlation_backward: grad_output must have shape ",
              at::IntArrayRef(expected), " (the output's), got ", grad_output.sizes());
  const c10::cuda::CUDAGuard guard(input1.device());
  // (before the allocations: the pooled path makes its own gradients)
  if (input1.numel() > 0 && patch_by_pool(input1, g, false)) {
    return correlation_backward_by_pool(grad_output, input1, input2, g);
  }
  const auto opts = input1.options().memory_format(at::MemoryFormat::Contiguous);
  auto grad1 = at::empty(input1.sizes(), opts);
  auto grad2 = at::empty(input2.sizes(), opts);
  if (grad1.numel() == 0) return {grad1, grad2};
  const cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  if (backward_nhwc(grad_output, input1, input2, grad1, grad2, g, stream)) return {grad1, grad2};
  const auto grad = grad_output.contiguous();
  const auto f1 = input1.contiguous();
  const auto f2 = input2.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, f1.scalar_type(), "correlation_backward_cuda", [&] {
    if constexpr (!std::is_same_v<scalar_t, double>) {
      if (g.k == 1 && g.s1 == 1) {
        const int TO = pick_to(g.D);
        BackwardTiling t;
        if (plan_backward(g, TO, t)) {
          switch (TO) {
            case 1: launch_backward_k1<1, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream); return;
            case 3: launch_backward_k1<3, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream); return;
            case 5: launch_backward_k1<5, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream); return;
            default: launch_backward_k1<7, scalar_t>(grad, f1, f2, grad1, grad2, g, t, stream); return;
          }
        }
      }
    }
    const int64_t n = grad1.numel();
    const int blocks = grid_for(generic_blocks(n));
    correlation_backward_generic<scalar_t, false><<<blocks, kGenericThreads, 0, stream>>>(
        grad.const_data_ptr<scalar_t>(), f2.const_data_ptr<scalar_t>(), grad1.mutable_data_ptr<scalar_t>(), g, n);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    correlation_backward_generic<scalar_t, true><<<blocks, kGenericThreads, 0, stream>>>(
        grad.const_data_ptr<scalar_t>(), f1.const_data_ptr<scalar_t>(), grad2.mutable_data_ptr<scalar_t>(), g, n);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {grad1, grad2};
}

}  // namespace
}  // namespace distancenet_ops

TORCH_LIBRARY_IMPL(distancenet_ops, CUDA, m) {
  m.impl("correlation", &distancenet_ops::correlation_cuda);
  m.impl("correlation_backward", &distancenet_ops::correlation_backward_cuda);
}
