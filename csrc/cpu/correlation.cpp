// CPU kernels of distancenet_ops::correlation and correlation_backward (schema: csrc/correlation.cpp).
//
// Layout. Each input is repacked once per call into channels-last rows, widened to float32 (float64 stays
// float64, so 16-bit inputs accumulate in float32), zero-padded on the left and right by as many columns as the
// displacements and tiles reach and in channels to a multiple of 64 bytes. Every vector load is then aligned and
// needs no bounds test. Rows are not padded: a kernel tap whose row lies outside the image contributes zero and
// is skipped.
//
// Forward: one task per (b, y, p) (output row y, vertical displacement p), parallel over all of them. For that row
// out[o, x] = sum over taps <f1[x*s1 + ..], f2[x*s1 + o*s2 + ..]> is a band of a row-by-row GEMM. A micro-kernel
// keeps XB x's times NO o's of dot products in registers as vectors over channels (the channel loop is innermost).
// The x's of a tile are t = s2/s1 apart, so (x_m, o) and (x_m', o') read the same f2 pixel whenever m + o = m' + o':
// per channel vector it loads XB vectors of f1 and XB + NO - 1 of f2 for XB*NO FMAs (AVX-512: 4 x 5 = 20 FMAs for
// 12 loads), which makes it FMA-bound; a transposing shuffle tree then sums the XB*NO vectors' lanes. When s1 does
// not divide s2 no two pairs share a pixel and the tile is one x wide.
//
// Backward, a gather (each gradient element is written once, by one thread, in a fixed order: deterministic).
//   grad1[Y, X] = sum_{p,o} w1_p[X, o] * f2[Y + p*s2, X + o*s2],  w1_p[X, o] = sum_{j,i} g[p, o, y, x]
//     over the taps (j, i) with y*s1 + d + j - P = Y and x*s1 + d + i - P = X;
//   grad2[Y, X] = sum_{p,o} w2_p[X, o] * f1[Y - p*s2, X - o*s2],  w2_p[X, o] = sum_{j,i} g[p, o, y, x]
//     over y*s1 + d + j - P = Y - p*s2 and x*s1 + d + i - P = X - o*s2
// (times 1/(k*k*C)). One task per (gradient, b, Y) first gathers the weights w_p into a small table (zero where
// no output touched the pixel), then runs a micro-kernel that keeps XB X's times CB channel vectors of the gradient
// in registers and, for each of the D*D displacements, multiplies a broadcast weight into CB vectors of the other
// input; X's s2 apart share those vectors as in the forward. It is FMA-bound too, at twice the forward's FLOPs.
// The tiles of one residue class of X mod s2 run one after another (they read overlapping columns of the other
// input), their sums go to a row buffer, and the gradient row is written from it in runs along X. Against tiles in
// X order, each writing its XB columns straight into the gradient: one thread, FlowNetC batch 1, a median of 67.2
// ms instead of 79.1 (2-core AMD EPYC). The inputs are packed for the backward by channel chunk and column class
// (ChunkedRows), so that a tile reads runs of consecutive lines.
//
// ISA: the kernels are written with GCC vector extensions and compiled three times, for AVX-512, AVX2+FMA and the
// x86-64 baseline (explicit target attributes, chosen at run time with __builtin_cpu_supports), so the binary
// runs on any x86-64 CPU. DISTANCENET_OPS_CPU_ISA=avx2|baseline forces a lower one (for tests and comparisons).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <numeric>
#include <string>
#include <utility>
#include <vector>

// Vectors are only passed between always-inlined functions, so GCC's note on the 64-byte vector ABI is moot.
#pragma GCC diagnostic ignored "-Wpsabi"

namespace distancenet_ops {
namespace {

using index_t = int64_t;

#define DNO_INLINE inline __attribute__((always_inline))

// ---- parameters -----------------------------------------------------------------------------------------------

struct Problem {
  index_t batch, channels, height, width, out_h, out_w;
  index_t k, d, s1, s2, pad, radius, side;  // side = D = 2R + 1
};

index_t ceil_div(index_t a, index_t b) {
  return a >= 0 ? (a + b - 1) / b : -((-a) / b);
}

std::string shape_string(const at::Tensor& t) {
  std::string s = "(";
  for (int64_t i = 0; i < t.dim(); ++i) s += (i ? "," : "") + std::to_string(t.size(i));
  return s + ")";
}

void check_params(int64_t k, int64_t d, int64_t s1, int64_t s2, int64_t pad) {
  TORCH_CHECK(k >= 1, "correlation: kernel_size must be a positive odd int, got ", k);
  TORCH_CHECK(k % 2 == 1, "correlation: kernel_size must be odd (the patch has a centre), got ", k);
  TORCH_CHECK(d >= 0, "correlation: max_displacement must be non-negative, got ", d);
  TORCH_CHECK(s1 >= 1, "correlation: stride1 must be positive, got ", s1);
  TORCH_CHECK(s2 >= 1, "correlation: stride2 must be positive, got ", s2);
  TORCH_CHECK(pad >= 0, "correlation: padding must be non-negative, got ", pad);
}

void check_input(const char* name, const at::Tensor& t) {
  TORCH_CHECK(t.device().is_cpu(), "correlation: ", name, " must be a CPU tensor for the cpu kernel, got ",
              t.device());
  TORCH_CHECK(t.dim() == 4, "correlation: ", name, " must be 4-D (batch, channels, height, width), got ", t.dim(),
              "-D with shape ", shape_string(t));
  const auto type = t.scalar_type();
  TORCH_CHECK(type == at::kHalf || type == at::kBFloat16 || type == at::kFloat || type == at::kDouble,
              "correlation: ", name, " must be float16, bfloat16, float32 or float64, got ", type);
}

Problem make_problem(const at::Tensor& input1, const at::Tensor& input2, int64_t k, int64_t d, int64_t s1,
                     int64_t s2, int64_t pad) {
  check_params(k, d, s1, s2, pad);
  check_input("input1", input1);
  check_input("input2", input2);
  TORCH_CHECK(input1.sizes() == input2.sizes(), "correlation: input1 and input2 must have the same shape, got ",
              shape_string(input1), " and ", shape_string(input2));
  TORCH_CHECK(input1.scalar_type() == input2.scalar_type(),
              "correlation: input1 and input2 must have the same dtype, got ", input1.scalar_type(), " and ",
              input2.scalar_type());
  Problem pb;
  pb.batch = input1.size(0);
  pb.channels = input1.size(1);
  pb.height = input1.size(2);
  pb.width = input1.size(3);
  pb.k = k;
  pb.d = d;
  pb.s1 = s1;
  pb.s2 = s2;
  pb.pad = pad;
  pb.radius = d / s2;
  pb.side = 2 * pb.radius + 1;
  TORCH_CHECK(pb.channels >= 1, "correlation: inputs must have at least one channel, got shape ",
              shape_string(input1));
  const index_t border = d + (k - 1) / 2;
  pb.out_h = ceil_div(pb.height + 2 * pad - 2 * border, s1);
  pb.out_w = ceil_div(pb.width + 2 * pad - 2 * border, s1);
  TORCH_CHECK(pb.out_h > 0 && pb.out_w > 0, "correlation: the output would be empty (", pb.out_h, "x", pb.out_w,
              "): inputs of ", pb.height, "x", pb.width, " with padding ", pad,
              " must exceed twice max_displacement + kernel_size//2 = ", 2 * border, " in height and width");
  return pb;
}

// ---- packed inputs --------------------------------------------------------------------------------------------

// Channels-last rows with `left` zero columns before column 0; pixel (b, y, x) starts at at(b, y, x).
template <class T>
struct PackedRows {
  const T* data;
  index_t batch_stride, row_stride, cp, left;
  DNO_INLINE const T* at(index_t b, index_t y, index_t x) const {
    return data + b * batch_stride + y * row_stride + (x + left) * cp;
  }
};

// elements of this type in one 64-byte cache line
index_t line_elements(at::ScalarType type) { return 64 / static_cast<index_t>(at::elementSize(type)); }

// 64 bytes of channels: a whole number of vectors for every ISA below, and aligned rows.
index_t padded_channels(index_t channels, at::ScalarType type) {
  return ceil_div(channels, line_elements(type)) * line_elements(type);
}

// rows[b, y][pixel_at(x, c)] = input[b, c, y, x] converted to T, for c in runs of channel_tile (<= 16) that
// pixel_at keeps contiguous: the NCHW -> NHWC transpose in 16 x 16 tiles through a buffer, so that both the reads
// (along x) and the writes (along c) are runs. ATen's strided copy does the same transpose element by element and
// took a fifth of the forward's time (and more than the kernel on small shapes).
// (no-tree-loop-distribute-patterns: GCC would turn each 16-element run copy into a memmove call, which costs more
// than the copy; a profile showed a tenth of a forward's time in memmove at C=64)
template <class S, class T, class PixelAt>
__attribute__((optimize("no-tree-loop-distribute-patterns")))
void transpose_rows(const at::Tensor& input, T* rows, index_t row_stride, const PixelAt& pixel_at,
                    index_t channel_tile, bool clear_rows) {
  constexpr index_t kTile = 16;
  const index_t batch = input.size(0), channels = input.size(1), height = input.size(2), width = input.size(3);
  const index_t sb = input.stride(0), sc = input.stride(1), sh = input.stride(2), sw = input.stride(3);
  const S* src = input.const_data_ptr<S>();
  at::parallel_for(0, batch * height, 1, [&](index_t begin, index_t end) {
    T tile[kTile][kTile];
    for (index_t task = begin; task < end; ++task) {
      const index_t b = task / height, y = task % height;
      const S* plane = src + b * sb + y * sh;
      T* out = rows + task * row_stride;
      // zeroing a row just before filling it keeps the row in cache for both passes
      if (clear_rows) std::fill(out, out + row_stride, T(0));
      for (index_t c0 = 0; c0 < channels; c0 += channel_tile) {
        const index_t nc = std::min(channel_tile, channels - c0);
        for (index_t x0 = 0; x0 < width; x0 += kTile) {
          const index_t nx = std::min(kTile, width - x0);
          for (index_t c = 0; c < nc; ++c) {
            const S* run = plane + (c0 + c) * sc + x0 * sw;
            for (index_t x = 0; x < nx; ++x) tile[c][x] = static_cast<T>(run[x * sw]);
          }
          for (index_t x = 0; x < nx; ++x) {
            T* run = out + pixel_at(x0 + x, c0);
            for (index_t c = 0; c < nc; ++c) run[c] = tile[c][x];
          }
        }
      }
    }
  });
}

template <class PixelAt>
void transpose_into(const at::Tensor& input, at::ScalarType type, at::Tensor& rows, const PixelAt& pixel_at,
                    index_t channel_tile = 16, bool clear_rows = false) {
  if (type == at::kDouble) {
    transpose_rows<double, double>(input, rows.data_ptr<double>(), rows.stride(1), pixel_at, channel_tile,
                                   clear_rows);
  } else {
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, input.scalar_type(), "correlation_pack_rows", [&] {
      transpose_rows<scalar_t, float>(input, rows.data_ptr<float>(), rows.stride(1), pixel_at, channel_tile,
                                      clear_rows);
    });
  }
}

// Columns [lo, hi] of the image must be readable (zero outside [0, W)).
at::Tensor pack_rows(const at::Tensor& input, at::ScalarType type, index_t lo, index_t hi, index_t cp) {
  const index_t channels = input.size(1), width = input.size(3);
  const index_t left = std::max<index_t>(0, -lo), right = std::max<index_t>(0, hi - (width - 1));
  at::Tensor rows = at::empty({input.size(0), input.size(2), left + width + right, cp},
                              input.options().dtype(type));
  if (left > 0) rows.narrow(2, 0, left).zero_();
  if (right > 0) rows.narrow(2, left + width, right).zero_();
  at::Tensor image = rows.narrow(2, left, width);
  if (cp > channels) image.narrow(3, channels, cp - channels).zero_();
  if (input.stride(1) == 1 && channels > 1) {  // channels-last already: runs along c on both sides
    image.narrow(3, 0, channels).copy_(input.permute({0, 2, 3, 1}));
  } else {
    transpose_into(input, type, rows, [&](index_t x, index_t c0) { return (x + left) * cp + c0; });
  }
  return rows;
}

// The backward's layout of an input, per (b, y): the channels in chunks of `chunk` (a tile's channel vectors; the
// last chunk narrower), and within a chunk the columns u = x + left by residue class mod s2: u = s2*j + phase at
// slot phase*per_phase + j. A tile's sweep over its columns (s2 apart) then reads one run of consecutive lines per
// row instead of one line every s2 pixels of all the channels: one thread, FlowNetC batch 1, a median of 50.4 ms
// instead of 59.9 (2-core AMD EPYC, 6 alternating runs). Skewing the row stride off a multiple of 64 lines, against
// L1 set conflicts between rows, made no difference.
struct ChunkLayout {
  index_t cp, chunk, s2, per_phase;  // cp channels; the columns in s2 classes of per_phase slots
  index_t row_elements() const { return cp * s2 * per_phase; }
  DNO_INLINE index_t width(index_t c0) const { return std::min(chunk, cp - c0); }
  // offset in a row of column u of the chunk that starts at channel c0
  DNO_INLINE index_t at(index_t c0, index_t u) const {
    return c0 * s2 * per_phase + ((u % s2) * per_phase + u / s2) * width(c0);
  }
};

template <class T>
struct ChunkedRows {  // the rows of one input in a ChunkLayout
  const T* data;
  index_t batch_stride, row_stride;
  DNO_INLINE const T* row(index_t b, index_t y) const { return data + b * batch_stride + y * row_stride; }
};

// Column u = x + left; zero outside the image and in the channels from C up to cp.
at::Tensor pack_chunks(const at::Tensor& input, at::ScalarType type, index_t left, const ChunkLayout& layout) {
  at::Tensor rows = at::empty({input.size(0), input.size(2), layout.row_elements()}, input.options().dtype(type));
  const index_t chunk = layout.chunk;
  transpose_into(input, type, rows, [&](index_t x, index_t c0) {
    return layout.at(c0 - c0 % chunk, x + left) + c0 % chunk;
  }, std::gcd<index_t>(16, chunk), /*clear_rows=*/true);  // runs that never cross a chunk
  return rows;
}

// ---- vectors --------------------------------------------------------------------------------------------------

template <class T, int Bytes>
struct VecOf {
  typedef T type __attribute__((vector_size(Bytes)));
};

template <class V, class T>
DNO_INLINE V load(const T* p) {
  V v;
  std::memcpy(&v, p, sizeof(V));
  return v;
}

// One level of the lane-sum tree: v and w each hold Q-interleaved partial sums of some dot products; the result
// holds twice as many dot products with half as many partials each (lane m: dot product m mod 2Q).
constexpr int pick_low(int lanes, int q, int m) {
  return m % (2 * q) < q ? 2 * q * (m / (2 * q)) + m % (2 * q) : lanes + 2 * q * (m / (2 * q)) + m % (2 * q) - q;
}
constexpr int pick_high(int lanes, int q, int m) {
  return m % (2 * q) < q ? 2 * q * (m / (2 * q)) + q + m % (2 * q) : lanes + 2 * q * (m / (2 * q)) + m % (2 * q);
}

template <int L, int Q, class V, std::size_t... M>
DNO_INLINE V combine(const V& v, const V& w, std::index_sequence<M...>) {
  return __builtin_shufflevector(v, w, pick_low(L, Q, M)...) + __builtin_shufflevector(v, w, pick_high(L, Q, M)...);
}

template <int L, int Q, class V>
DNO_INLINE void lane_sum_tree(V* t) {
#pragma GCC unroll 16
  for (int i = 0; i < L / (2 * Q); ++i) t[i] = combine<L, Q>(t[2 * i], t[2 * i + 1], std::make_index_sequence<L>{});
  if constexpr (2 * Q < L) lane_sum_tree<L, 2 * Q>(t);
}

// sums[i] = the sum of the lanes of acc[i], for i < N: L vectors in, one vector of L sums out (L - 1 shuffle
// pairs instead of L full horizontal reductions).
template <class V, class T, int N>
DNO_INLINE void lane_sums(const V* acc, T* sums) {
  constexpr int L = sizeof(V) / sizeof(T);
#pragma GCC unroll 4
  for (int g = 0; g < N; g += L) {
    V t[L];
#pragma GCC unroll 16
    for (int i = 0; i < L; ++i) t[i] = g + i < N ? acc[g + i] : V{};
    if constexpr (L > 1) lane_sum_tree<L, 1>(t);
    T lanes[L];
    std::memcpy(lanes, &t[0], sizeof(V));
    for (int i = 0; i < L && g + i < N; ++i) sums[g + i] = lanes[i];
  }
}

// ---- ISAs: vector width and register tiles (AVX-512 has 32 vector registers, the others 16) -------------------

constexpr int kMaxNo = 5;  // displacements per forward tile

struct Avx512 {
  static constexpr int bytes = 64, forward_xb = 4, backward_xb = 4, backward_cb = 4;
};
// AVX2's backward tile is 6 columns by 2 channel vectors, not 2 by 4: each vector of the other input that a column
// loads feeds 12 FMAs instead of 8. The rows a tile sweeps do not fit L1, so those loads come from L2; on a 2-core
// AMD EPYC (AVX2, 32 KB L1d) the backward took 29.1-33.2 ms instead of 33.9-39.6 (one thread, FlowNetC batch 1,
// the fastest of 9 calls in 5 alternating runs).
struct Avx2 {
  static constexpr int bytes = 32, forward_xb = 2, backward_xb = 6, backward_cb = 2;
};
struct Baseline {
  static constexpr int bytes = 16, forward_xb = 2, backward_xb = 2, backward_cb = 4;
};

// ---- forward --------------------------------------------------------------------------------------------------

template <class T>
struct Tap {  // one (j, i) of the kernel window for one output row: f1 and f2 at output column 0
  const T* a;
  const T* b;
};

template <class T>
struct ForwardArgs {
  Problem pb;
  PackedRows<T> f1, f2;
  T* out;  // (B, D*D, Ho, Wo) contiguous
  T scale;
  bool shared_tile;  // s1 divides s2: tiles of several x's, t = s2/s1 apart
};

// dots[m*NO + o] = sum over taps and channels of f1[x_m] * f2[x_m + o] (columns relative to the tile's origin).
template <class V, class T, int XB, int NO>
DNO_INLINE void forward_tile(const Tap<T>* taps, int n_taps, index_t a_shift, index_t b_shift, index_t step,
                             index_t cp, T* dots) {
  constexpr int L = sizeof(V) / sizeof(T);
  V acc[XB * NO];
#pragma GCC unroll 32
  for (int i = 0; i < XB * NO; ++i) acc[i] = V{};
  for (int tap = 0; tap < n_taps; ++tap) {
    const T* a = taps[tap].a + a_shift;
    const T* b = taps[tap].b + b_shift;
    for (index_t c = 0; c < cp; c += L) {
      V av[XB];
#pragma GCC unroll 8
      for (int m = 0; m < XB; ++m) av[m] = load<V>(a + m * step + c);
#pragma GCC unroll 16
      for (int n = 0; n < XB + NO - 1; ++n) {
        const V bv = load<V>(b + n * step + c);
#pragma GCC unroll 8
        for (int m = 0; m < XB; ++m) {
          if (n - m >= 0 && n - m < NO) acc[m * NO + n - m] += av[m] * bv;
        }
      }
    }
  }
  lane_sums<V, T, XB * NO>(acc, dots);
}

template <class V, class T, int XB, int NO>
DNO_INLINE void forward_chunk(const ForwardArgs<T>& args, const Tap<T>* taps, int n_taps, T* out_rows,
                              index_t o_first, index_t t) {
  const Problem& pb = args.pb;
  const index_t cp = args.f1.cp, step = pb.s2 * cp, plane = pb.out_h * pb.out_w;
  T dots[XB * NO];
  for (index_t group = 0; group < pb.out_w; group += t * XB) {
    for (index_t phase = 0; phase < t && group + phase < pb.out_w; ++phase) {
      const index_t xs = group + phase;
      forward_tile<V, T, XB, NO>(taps, n_taps, xs * pb.s1 * cp, (xs * pb.s1 + (o_first - pb.radius) * pb.s2) * cp,
                                 step, cp, dots);
      for (int m = 0; m < XB && xs + t * m < pb.out_w; ++m) {
        for (int o = 0; o < NO; ++o) out_rows[(o_first + o) * plane + xs + t * m] = dots[m * NO + o] * args.scale;
      }
    }
  }
}

template <class V, class T, int XB>
DNO_INLINE void forward_row(const ForwardArgs<T>& args, const Tap<T>* taps, int n_taps, T* out_rows,
                            index_t t) {
  // D displacements in chunks of at most kMaxNo, as even as possible (21 = 5 + 4 + 4 + 4 + 4).
  const index_t side = args.pb.side, chunks = ceil_div(side, kMaxNo);
  index_t o_first = 0;
  for (index_t chunk = 0; chunk < chunks; ++chunk) {
    const index_t no = side / chunks + (chunk < side % chunks ? 1 : 0);
    switch (no) {
      case 1: forward_chunk<V, T, XB, 1>(args, taps, n_taps, out_rows, o_first, t); break;
      case 2: forward_chunk<V, T, XB, 2>(args, taps, n_taps, out_rows, o_first, t); break;
      case 3: forward_chunk<V, T, XB, 3>(args, taps, n_taps, out_rows, o_first, t); break;
      case 4: forward_chunk<V, T, XB, 4>(args, taps, n_taps, out_rows, o_first, t); break;
      default: forward_chunk<V, T, XB, kMaxNo>(args, taps, n_taps, out_rows, o_first, t); break;
    }
    o_first += no;
  }
}

// Tasks of B*Ho*D, task = (b*Ho + y)*D + (p + R), taken in batches from `next` (see parallel_tasks).
template <class T, class Isa>
DNO_INLINE void forward_range(const ForwardArgs<T>& args, std::atomic<index_t>& next, index_t tasks,
                              index_t batch) {
  using V = typename VecOf<T, Isa::bytes>::type;
  const Problem& pb = args.pb;
  const index_t side = pb.side, plane = pb.out_h * pb.out_w;
  std::vector<Tap<T>> taps(pb.k * pb.k);
  for (index_t begin; (begin = next.fetch_add(batch)) < tasks;) {
    for (index_t task = begin; task < std::min(begin + batch, tasks); ++task) {
      const index_t pi = task % side, y = (task / side) % pb.out_h, b = task / (side * pb.out_h);
      const index_t p = pi - pb.radius;
      int n_taps = 0;
      for (index_t j = 0; j < pb.k; ++j) {
        const index_t y1 = y * pb.s1 + pb.d + j - pb.pad, y2 = y1 + p * pb.s2;
        if (y1 < 0 || y1 >= pb.height || y2 < 0 || y2 >= pb.height) continue;
        for (index_t i = 0; i < pb.k; ++i) {
          const index_t x1 = pb.d + i - pb.pad;
          taps[n_taps++] = Tap<T>{args.f1.at(b, y1, x1), args.f2.at(b, y2, x1)};
        }
      }
      T* out_rows = args.out + (b * side * side + pi * side) * plane + y * pb.out_w;  // + o*plane + x
      if (n_taps == 0) {  // both rows of every tap lie in the zero padding
        for (index_t o = 0; o < side; ++o) std::fill(out_rows + o * plane, out_rows + o * plane + pb.out_w, T(0));
        continue;
      }
      if (args.shared_tile) {
        forward_row<V, T, Isa::forward_xb>(args, taps.data(), n_taps, out_rows, pb.s2 / pb.s1);
      } else {
        forward_row<V, T, 1>(args, taps.data(), n_taps, out_rows, 1);
      }
    }
  }
}

// ---- backward -------------------------------------------------------------------------------------------------

template <class T>
struct BackwardArgs {
  Problem pb;
  ChunkLayout layout;  // of both inputs' rows
  ChunkedRows<T> f1, f2;
  const T* grad_out;  // (B, D*D, Ho, Wo) with strides gs
  index_t gs[4];
  T* grad1;  // (B, C, H, W) contiguous
  T* grad2;
  T scale;
  index_t table_rows;  // columns X covered by the tiles (W rounded up to whole tiles)
};

// result[m][c] = sum over displacement rows q and o of w_q[X_m, o] * F_q[X_m + o*s2][c], X_m = X_0 + m*s2, for
// the CB channel vectors starting at the shifts. Weights of columns X_m with m + o = n share one load of F.
template <class V, class T, int XB, int CB, bool Checked>
DNO_INLINE void gather_column(V (&acc)[XB][CB], const T* f, const T* w, int n, index_t f_step, index_t w_step,
                              index_t side) {
  constexpr int L = sizeof(V) / sizeof(T);
  V fv[CB];
#pragma GCC unroll 8
  for (int cv = 0; cv < CB; ++cv) fv[cv] = load<V>(f + n * f_step + cv * L);
#pragma GCC unroll 8
  for (int m = 0; m < XB; ++m) {
    if (Checked && (n - m < 0 || n - m >= side)) continue;
    const T weight = w[m * w_step + n - m];
#pragma GCC unroll 8
    for (int cv = 0; cv < CB; ++cv) acc[m][cv] += fv[cv] * weight;
  }
}

// sums[m * sums_step + c], c < CB*L: the tile's column X_m, for the CB channel vectors starting at the shifts.
template <class V, class T, int XB, int CB>
DNO_INLINE void gather_tile(const T* const* rows, const T* const* tables, int n_rows, index_t f_shift,
                            index_t w_shift, index_t side, index_t f_step, index_t w_step, T* sums,
                            index_t sums_step) {
  constexpr int L = sizeof(V) / sizeof(T);
  V acc[XB][CB];
#pragma GCC unroll 8
  for (int m = 0; m < XB; ++m) {
#pragma GCC unroll 8
    for (int cv = 0; cv < CB; ++cv) acc[m][cv] = V{};
  }
  // n = m + o runs over 0 .. XB + D - 2; for n in [XB-1, D-1] every m has its o in range.
  const int n_end = static_cast<int>(XB + side - 1);
  const int steady_begin = XB - 1, steady_end = static_cast<int>(std::max<index_t>(side, XB - 1));
  for (int q = 0; q < n_rows; ++q) {
    const T* f = rows[q] + f_shift;
    const T* w = tables[q] + w_shift;
    for (int n = 0; n < steady_begin; ++n) gather_column<V, T, XB, CB, true>(acc, f, w, n, f_step, w_step, side);
    for (int n = steady_begin; n < steady_end; ++n)
      gather_column<V, T, XB, CB, false>(acc, f, w, n, f_step, w_step, side);
    for (int n = steady_end; n < n_end; ++n) gather_column<V, T, XB, CB, true>(acc, f, w, n, f_step, w_step, side);
  }
#pragma GCC unroll 8
  for (int m = 0; m < XB; ++m) {
#pragma GCC unroll 8
    for (int cv = 0; cv < CB; ++cv) std::memcpy(sums + m * sums_step + cv * L, &acc[m][cv], sizeof(V));
  }
}

// The weights of one gradient row Y for vertical displacement p, table[X*D + o'] with o' = o + R for grad1 and
// R - o for grad2 (so that both read the other input at column X + (o' - R)*s2). False if no output row uses it.
template <class T>
DNO_INLINE bool gather_weights(const BackwardArgs<T>& args, bool second, index_t b, index_t y_in, index_t pi,
                               T* table) {
  const Problem& pb = args.pb;
  const index_t side = pb.side;
  bool used = false;
  for (index_t j = 0; j < pb.k; ++j) {
    // y_in is the tap's f1 row: y*s1 + d + j - P = y_in
    const index_t num = y_in + pb.pad - pb.d - j;
    if (num < 0 || num % pb.s1 != 0 || num / pb.s1 >= pb.out_h) continue;
    const index_t y = num / pb.s1;
    if (!used) std::fill(table, table + args.table_rows * side, T(0));
    used = true;
    for (index_t oi = 0; oi < side; ++oi) {
      const index_t o = oi - pb.radius;
      const T* g = args.grad_out + b * args.gs[0] + (pi * side + oi) * args.gs[1] + y * args.gs[2];
      const index_t column = second ? side - 1 - oi : oi;
      for (index_t i = 0; i < pb.k; ++i) {
        // the gradient's column X = x*s1 + offset; keep X in [0, W)
        const index_t offset = pb.d + i - pb.pad + (second ? o * pb.s2 : 0);
        const index_t x_begin = std::max<index_t>(0, ceil_div(-offset, pb.s1));
        const index_t x_end = std::min<index_t>(pb.out_w, ceil_div(pb.width - offset, pb.s1));
        for (index_t x = x_begin; x < x_end; ++x) table[(x * pb.s1 + offset) * side + column] += g[x * args.gs[3]];
      }
    }
  }
  return used;
}

template <class V, class T, int XB, int CB>
DNO_INLINE void gather_channels(const BackwardArgs<T>& args, const T* const* rows, const T* const* tables,
                                int n_rows, index_t c0, T* sums, T* grad_row) {
  const Problem& pb = args.pb;
  constexpr int L = sizeof(V) / sizeof(T);
  constexpr index_t chunk = CB * L;  // channels a column of sums holds
  const index_t side = pb.side, plane = pb.height * pb.width;
  const ChunkLayout& layout = args.layout;
  // one residue class of columns mod s2 at a time: its tiles, one after another, read overlapping columns
  for (index_t phase = 0; phase < pb.s2 && phase < pb.width; ++phase) {
    for (index_t xs = phase; xs < pb.width; xs += pb.s2 * XB) {
      gather_tile<V, T, XB, CB>(rows, tables, n_rows, layout.at(c0, xs), xs * side, side, chunk,
                                pb.s2 * side, sums + xs * chunk, pb.s2 * chunk);
    }
  }
  const index_t c_end = std::min<index_t>(pb.channels, c0 + chunk);
  for (index_t c = c0; c < c_end; ++c) {
    for (index_t x = 0; x < pb.width; ++x) grad_row[c * plane + x] = sums[x * chunk + (c - c0)] * args.scale;
  }
}

// Tasks of 2*B*H, task = (gradient*B + b)*H + Y, taken in batches from `next` (see parallel_tasks).
template <class T, class Isa>
DNO_INLINE void backward_range(const BackwardArgs<T>& args, std::atomic<index_t>& next, index_t tasks,
                               index_t batch) {
  using V = typename VecOf<T, Isa::bytes>::type;
  constexpr int L = Isa::bytes / sizeof(T), XB = Isa::backward_xb, CB = Isa::backward_cb;
  const Problem& pb = args.pb;
  const index_t side = pb.side, cp = args.layout.cp;
  std::vector<T> table_store(side * args.table_rows * side);
  std::vector<const T*> rows(side), tables(side);
  std::vector<T> sums(args.table_rows * CB * L);
  for (index_t begin; (begin = next.fetch_add(batch)) < tasks;) {
    for (index_t task = begin; task < std::min(begin + batch, tasks); ++task) {
      const bool second = task >= pb.batch * pb.height;
      const index_t b = (task / pb.height) % pb.batch, y_grad = task % pb.height;
      const ChunkedRows<T>& other = second ? args.f1 : args.f2;
      T* grad_row = (second ? args.grad2 : args.grad1) + b * pb.channels * pb.height * pb.width + y_grad * pb.width;
      int n_rows = 0;
      for (index_t pi = 0; pi < side; ++pi) {
        const index_t shift = (pi - pb.radius) * pb.s2;
        const index_t y_other = second ? y_grad - shift : y_grad + shift;
        if (y_other < 0 || y_other >= pb.height) continue;
        T* table = table_store.data() + n_rows * args.table_rows * side;
        if (!gather_weights(args, second, b, second ? y_other : y_grad, pi, table)) continue;
        rows[n_rows] = other.row(b, y_other);
        tables[n_rows] = table;
        ++n_rows;
      }
      if (n_rows == 0) {
        for (index_t c = 0; c < pb.channels; ++c) {
          std::fill(grad_row + c * pb.height * pb.width, grad_row + c * pb.height * pb.width + pb.width, T(0));
        }
        continue;
      }
      for (index_t c0 = 0; c0 < cp; c0 += CB * L) {
        const T* const* row_ptrs = rows.data();
        const T* const* table_ptrs = tables.data();
        switch (std::min<index_t>(CB, (cp - c0) / L)) {
          case 1: gather_channels<V, T, XB, 1>(args, row_ptrs, table_ptrs, n_rows, c0, sums.data(), grad_row); break;
          case 2: gather_channels<V, T, XB, 2>(args, row_ptrs, table_ptrs, n_rows, c0, sums.data(), grad_row); break;
          case 3: gather_channels<V, T, XB, 3>(args, row_ptrs, table_ptrs, n_rows, c0, sums.data(), grad_row); break;
          default: gather_channels<V, T, XB, CB>(args, row_ptrs, table_ptrs, n_rows, c0, sums.data(), grad_row); break;
        }
      }
    }
  }
}

// ---- per-ISA entry points and dispatch ------------------------------------------------------------------------

#define DNO_TARGET_AVX512 __attribute__((target("avx512f,avx2,fma")))
#define DNO_TARGET_AVX2 __attribute__((target("avx2,fma")))
#define DNO_TARGET_BASELINE

#define DNO_DEFINE_ENTRY(isa, type)                                                                          \
  DNO_TARGET_##isa void forward_##isa##_##type(const ForwardArgs<type>& a, std::atomic<index_t>& next,       \
                                                index_t tasks, index_t batch) {                              \
    forward_range<type, isa##_t>(a, next, tasks, batch);                                                     \
  }                                                                                                          \
  DNO_TARGET_##isa void backward_##isa##_##type(const BackwardArgs<type>& a, std::atomic<index_t>& next,     \
                                                 index_t tasks, index_t batch) {                             \
    backward_range<type, isa##_t>(a, next, tasks, batch);                                                    \
  }

using AVX512_t = Avx512;
using AVX2_t = Avx2;
using BASELINE_t = Baseline;
DNO_DEFINE_ENTRY(AVX512, float)
DNO_DEFINE_ENTRY(AVX512, double)
DNO_DEFINE_ENTRY(AVX2, float)
DNO_DEFINE_ENTRY(AVX2, double)
DNO_DEFINE_ENTRY(BASELINE, float)
DNO_DEFINE_ENTRY(BASELINE, double)

enum class Level { kBaseline = 0, kAvx2 = 1, kAvx512 = 2 };

Level detect_level() {
  __builtin_cpu_init();
  Level level = Level::kBaseline;
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
    level = __builtin_cpu_supports("avx512f") ? Level::kAvx512 : Level::kAvx2;
  }
  const char* forced = std::getenv("DISTANCENET_OPS_CPU_ISA");
  if (forced != nullptr && *forced != '\0') {
    const std::string name(forced);
    TORCH_CHECK(name == "avx512" || name == "avx2" || name == "baseline",
                "correlation: DISTANCENET_OPS_CPU_ISA must be avx512, avx2 or baseline, got '", name, "'");
    const Level wanted = name == "avx512" ? Level::kAvx512 : name == "avx2" ? Level::kAvx2 : Level::kBaseline;
    level = std::min(level, wanted);  // never above what the CPU runs
  }
  return level;
}

Level cpu_level() {
  static const Level level = detect_level();
  return level;
}

template <class T>
struct Entries;
template <>
struct Entries<float> {
  static constexpr void (*forward[3])(const ForwardArgs<float>&, std::atomic<index_t>&, index_t, index_t) = {
      forward_BASELINE_float, forward_AVX2_float, forward_AVX512_float};
  static constexpr void (*backward[3])(const BackwardArgs<float>&, std::atomic<index_t>&, index_t, index_t) = {
      backward_BASELINE_float, backward_AVX2_float, backward_AVX512_float};
};
template <>
struct Entries<double> {
  static constexpr void (*forward[3])(const ForwardArgs<double>&, std::atomic<index_t>&, index_t, index_t) = {
      forward_BASELINE_double, forward_AVX2_double, forward_AVX512_double};
  static constexpr void (*backward[3])(const BackwardArgs<double>&, std::atomic<index_t>&, index_t, index_t) = {
      backward_BASELINE_double, backward_AVX2_double, backward_AVX512_double};
};

int forward_xb(Level level) {
  return level == Level::kAvx512 ? Avx512::forward_xb : level == Level::kAvx2 ? Avx2::forward_xb
                                                                              : Baseline::forward_xb;
}
int backward_xb(Level level) {
  return level == Level::kAvx512 ? Avx512::backward_xb : level == Level::kAvx2 ? Avx2::backward_xb
                                                                               : Baseline::backward_xb;
}

// channels a backward tile holds: its channel vectors times the lanes of one
index_t backward_chunk(Level level, at::ScalarType type) {
  const index_t element = static_cast<index_t>(at::elementSize(type));
  return level == Level::kAvx512 ? Avx512::backward_cb * Avx512::bytes / element
       : level == Level::kAvx2   ? Avx2::backward_cb * Avx2::bytes / element
                                 : Baseline::backward_cb * Baseline::bytes / element;
}

at::ScalarType compute_type(const at::Tensor& input) {
  return input.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
}

// Runs entry(next, tasks, batch) on every thread, the threads taking batches of tasks from the shared counter
// `next` until none are left. A static split would make the whole op wait for a preempted thread's half on a
// shared machine; each task's result is the same whichever thread computes it, so this stays deterministic.
template <class Entry>
void parallel_tasks(index_t tasks, index_t flops_per_task, const Entry& entry) {
  const index_t min_batch = std::max<index_t>(1, 200000 / std::max<index_t>(1, flops_per_task));  // ~0.1 ms
  const index_t threads = std::min<index_t>(at::get_num_threads(), ceil_div(tasks, min_batch));
  const index_t batch = std::max<index_t>(min_batch, tasks / (16 * std::max<index_t>(1, threads)));
  std::atomic<index_t> next{0};
  at::parallel_for(0, std::max<index_t>(1, threads), 1,
                   [&](index_t, index_t) { entry(next, tasks, batch); });  // nested: one call does it all
}

template <class T>
void run_forward(const Problem& pb, const at::Tensor& input1, const at::Tensor& input2, at::Tensor& out) {
  const Level level = cpu_level();
  const bool shared_tile = pb.s2 % pb.s1 == 0;
  const index_t xb = shared_tile ? forward_xb(level) : 1, t = shared_tile ? pb.s2 / pb.s1 : 1;
  // Columns the tiles read: x up to the last whole tile, taps i < k, displacements |o| <= R.
  const index_t x_last = ceil_div(pb.out_w, t * xb) * t * xb - 1;
  const index_t lo = pb.d - pb.pad, hi = x_last * pb.s1 + pb.d + pb.k - 1 - pb.pad, reach = pb.radius * pb.s2;
  const auto type = compute_type(input1);
  const index_t cp = padded_channels(pb.channels, type);
  const at::Tensor rows1 = pack_rows(input1, type, lo, hi, cp);
  const at::Tensor rows2 = pack_rows(input2, type, lo - reach, hi + reach, cp);
  ForwardArgs<T> args;
  args.pb = pb;
  args.f1 = PackedRows<T>{rows1.data_ptr<T>(), rows1.stride(0), rows1.stride(1), cp, std::max<index_t>(0, -lo)};
  args.f2 = PackedRows<T>{rows2.data_ptr<T>(), rows2.stride(0), rows2.stride(1), cp,
                          std::max<index_t>(0, reach - lo)};
  args.out = out.data_ptr<T>();
  args.scale = static_cast<T>(1.0 / static_cast<double>(pb.k * pb.k * pb.channels));
  args.shared_tile = shared_tile;
  const auto entry = Entries<T>::forward[static_cast<int>(level)];
  const index_t tasks = pb.batch * pb.out_h * pb.side;
  parallel_tasks(tasks, 2 * pb.side * pb.out_w * pb.k * pb.k * pb.channels,
                 [&](std::atomic<index_t>& next, index_t n, index_t batch) { entry(args, next, n, batch); });
}

template <class T>
void run_backward(const Problem& pb, const at::Tensor& grad_out, const at::Tensor& input1,
                  const at::Tensor& input2, at::Tensor& grad1, at::Tensor& grad2) {
  const Level level = cpu_level();
  const index_t xb = backward_xb(level);
  const index_t table_rows = ceil_div(pb.width, pb.s2 * xb) * pb.s2 * xb;
  const index_t reach = pb.radius * pb.s2;
  const auto type = compute_type(input1);
  const index_t cp = padded_channels(pb.channels, type);
  const ChunkLayout layout{cp, backward_chunk(level, type), pb.s2, ceil_div(table_rows + 2 * reach, pb.s2)};
  const at::Tensor rows1 = pack_chunks(input1, type, reach, layout);
  const at::Tensor rows2 = pack_chunks(input2, type, reach, layout);
  BackwardArgs<T> args;
  args.pb = pb;
  args.layout = layout;
  args.f1 = ChunkedRows<T>{rows1.data_ptr<T>(), rows1.stride(0), rows1.stride(1)};
  args.f2 = ChunkedRows<T>{rows2.data_ptr<T>(), rows2.stride(0), rows2.stride(1)};
  args.grad_out = grad_out.data_ptr<T>();
  for (int i = 0; i < 4; ++i) args.gs[i] = grad_out.stride(i);
  args.grad1 = grad1.data_ptr<T>();
  args.grad2 = grad2.data_ptr<T>();
  args.scale = static_cast<T>(1.0 / static_cast<double>(pb.k * pb.k * pb.channels));
  args.table_rows = table_rows;
  const auto entry = Entries<T>::backward[static_cast<int>(level)];
  const index_t tasks = 2 * pb.batch * pb.height;
  parallel_tasks(tasks, 2 * pb.side * pb.side * pb.width * pb.channels,
                 [&](std::atomic<index_t>& next, index_t n, index_t batch) { entry(args, next, n, batch); });
}

at::Tensor correlation_cpu(const at::Tensor& input1, const at::Tensor& input2, int64_t kernel_size,
                           int64_t max_displacement, int64_t stride1, int64_t stride2, int64_t padding) {
  const Problem pb = make_problem(input1, input2, kernel_size, max_displacement, stride1, stride2, padding);
  const auto type = compute_type(input1);
  at::Tensor out = at::empty({pb.batch, pb.side * pb.side, pb.out_h, pb.out_w}, input1.options().dtype(type));
  if (pb.batch > 0) {
    if (type == at::kDouble) {
      run_forward<double>(pb, input1, input2, out);
    } else {
      run_forward<float>(pb, input1, input2, out);
    }
  }
  return out.scalar_type() == input1.scalar_type() ? out : out.to(input1.scalar_type());
}

std::tuple<at::Tensor, at::Tensor> correlation_backward_cpu(const at::Tensor& grad_output,
                                                            const at::Tensor& input1, const at::Tensor& input2,
                                                            int64_t kernel_size, int64_t max_displacement,
                                                            int64_t stride1, int64_t stride2, int64_t padding) {
  const Problem pb = make_problem(input1, input2, kernel_size, max_displacement, stride1, stride2, padding);
  TORCH_CHECK(grad_output.device().is_cpu(), "correlation_backward: grad_output must be a CPU tensor, got ",
              grad_output.device());
  const std::vector<int64_t> expected{pb.batch, pb.side * pb.side, pb.out_h, pb.out_w};
  TORCH_CHECK(grad_output.sizes() == at::IntArrayRef(expected), "correlation_backward: grad_output must have the "
              "output's shape (", pb.batch, ",", pb.side * pb.side, ",", pb.out_h, ",", pb.out_w, "), got ",
              shape_string(grad_output));
  TORCH_CHECK(grad_output.scalar_type() == input1.scalar_type(), "correlation_backward: grad_output must have the "
              "inputs' dtype ", input1.scalar_type(), ", got ", grad_output.scalar_type());
  const auto type = compute_type(input1);
  const auto options = input1.options().dtype(type);
  at::Tensor grad1 = at::empty({pb.batch, pb.channels, pb.height, pb.width}, options);
  at::Tensor grad2 = at::empty({pb.batch, pb.channels, pb.height, pb.width}, options);
  if (pb.batch > 0) {
    const at::Tensor grad = grad_output.to(type);  // a no-op for float32/float64: strides are handled
    if (type == at::kDouble) {
      run_backward<double>(pb, grad, input1, input2, grad1, grad2);
    } else {
      run_backward<float>(pb, grad, input1, input2, grad1, grad2);
    }
  }
  if (type != input1.scalar_type()) return {grad1.to(input1.scalar_type()), grad2.to(input1.scalar_type())};
  return {grad1, grad2};
}

}  // namespace
}  // namespace distancenet_ops

TORCH_LIBRARY_IMPL(distancenet_ops, CPU, m) {
  m.impl("correlation", &distancenet_ops::correlation_cpu);
  m.impl("correlation_backward", &distancenet_ops::correlation_backward_cpu);
}
