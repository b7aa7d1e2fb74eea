// The channels-last copy that the tensor-core kernels of correlation_mma.cuh read NCHW inputs (and grad_out)
// through: a transpose of each image's C x (H*W) matrix into (H*W) x C.
//
// The default; DISTANCENET_OPS_CUDA_TRANSPOSE=aten takes ATen's contiguous(ChannelsLast) instead. Why not ATen's:
// on the H200 at FlowNetC, batch 36, its two input copies took ~0.37 ms of the 1.61 ms float32 forward call and
// ~0.33 ms of the 0.85 ms bfloat16 one (notes v3.8): nearly the same time for half the bytes, ~1.2 TB/s in
// float32 and ~0.7 TB/s in bfloat16 (bytes read and written) against the 4.2 TB/s the device copies at. This one
// copies a float32 input in 53 us under ncu (~3.8 TB/s), and the calls went from 1.619 to 1.343 ms (float32) and
// 0.853 to 0.584 ms (bfloat16) forward, 5.558 to 5.069 and 2.403 to 1.892 ms backward (same run, notes v3.9).
//
// This copy moves a tile of 64 channels x 64 pixels of one image through shared memory, so that the reads run
// along pixels and the writes along channels, both coalesced; it moves 16 bytes an access where the pixel count
// (reads) or the channel count (writes) is a multiple of 16 bytes and the input is 16-byte aligned, single
// elements otherwise. The copy only moves bits, so it runs on unsigned integers of the element's size.
// Included by correlation.cu inside its anonymous namespace, as correlation_mma.cuh is.

constexpr int kLayoutTile = 64;  // channels and pixels of one tile
constexpr int kLayoutThreads = 256;
constexpr int kLayoutBlocksPerSm = 4;  // caps registers at 64: the reads in flight, not registers, set the pace

// N elements read as one access: a 16-byte vector (uint4) or one element
template <typename T, int N>
union LayoutPack {
  static_assert(N == 1 || sizeof(T) * N == 16, "one element or 16 bytes");
  std::conditional_t<N == 1, T, uint4> word;
  T v[N];
};

// The 32 bits of the elements from e on (one of 32 bits, two of 16).
template <typename T>
__device__ __forceinline__ uint32_t layout_word(const T* e) {
  if constexpr (sizeof(T) == 4) return e[0];
  else return uint32_t(e[0]) | uint32_t(e[1]) << 16;
}

// dst[0, N) = v as one access. (A 16-byte store spelled in PTX: nvcc 13 splits a uint4 assignment built from
// elements into four 4-byte stores.)
template <typename T, int N>
__device__ __forceinline__ void layout_store(T* dst, const T (&v)[N]) {
  if constexpr (N == 1) {
    dst[0] = v[0];
  } else {
    constexpr int kPerWord = 4 / sizeof(T);
    asm volatile("st.global.v4.b32 [%0], {%1, %2, %3, %4};" ::"l"(dst), "r"(layout_word(v)),
                 "r"(layout_word(v + kPerWord)), "r"(layout_word(v + 2 * kPerWord)),
                 "r"(layout_word(v + 3 * kPerWord))
                 : "memory");
  }
}

// out[b][p][c] = in[b][c][p] for C channels and HW pixels of each image; blocks walk the tiles (b, channel tile,
// pixel tile) in a grid-stride loop. VEC_IN > 1 needs HW % VEC_IN == 0 and a 16-byte aligned `in`, VEC_OUT > 1
// needs C % VEC_OUT == 0 (`out` is a fresh allocation), so a vector is either wholly inside the tensor or outside.
// A thread reads one pixel column of the tile (VEC_IN wide) in kReads channels kChannelsPerPass apart, and writes
// one channel column (VEC_OUT wide) of kWrites pixels kPixelsPerPass apart.
template <typename T, int VEC_IN, int VEC_OUT>
__global__ void __launch_bounds__(kLayoutThreads, kLayoutBlocksPerSm)
    correlation_channels_last_copy(const T* __restrict__ in, T* __restrict__ out, int64_t C, int64_t HW,
                                   int64_t c_tiles, int64_t p_tiles, int64_t tiles) {
  // [pixel][channel]; the one-element pad puts the column a read phase writes on more banks
  __shared__ T staged[kLayoutTile][kLayoutTile + 1];
  constexpr int kReadsPerChannel = kLayoutTile / VEC_IN, kWritesPerPixel = kLayoutTile / VEC_OUT;
  constexpr int kChannelsPerPass = kLayoutThreads / kReadsPerChannel;
  constexpr int kPixelsPerPass = kLayoutThreads / kWritesPerPixel;
  constexpr int kReads = kLayoutTile / kChannelsPerPass, kWrites = kLayoutTile / kPixelsPerPass;
  static_assert(kChannelsPerPass * kReadsPerChannel == kLayoutThreads, "whole channels a pass");
  static_assert(kPixelsPerPass * kWritesPerPixel == kLayoutThreads, "whole pixels a pass");
  const int read_c = threadIdx.x / kReadsPerChannel, read_p = threadIdx.x % kReadsPerChannel * VEC_IN;
  const int write_p = threadIdx.x / kWritesPerPixel, write_c = threadIdx.x % kWritesPerPixel * VEC_OUT;
  for (int64_t tile = blockIdx.x; tile < tiles; tile += gridDim.x) {
    const int64_t p0 = (tile % p_tiles) * kLayoutTile;
    const int64_t c0 = (tile / p_tiles % c_tiles) * kLayoutTile;
    const int64_t b = tile / p_tiles / c_tiles;
    // every read of the tile is issued before the first is waited for (kReads loads in flight a thread)
    const T* src = in + (b * C + c0 + read_c) * HW + p0 + read_p;
    const bool read_p_ok = p0 + read_p < HW;
    LayoutPack<T, VEC_IN> packs[kReads];
#pragma unroll
    for (int r = 0; r < kReads; ++r) {
      if (read_p_ok && c0 + read_c + r * kChannelsPerPass < C) {
        packs[r].word = *reinterpret_cast<const decltype(packs[r].word)*>(src + r * kChannelsPerPass * HW);
      }
    }
#pragma unroll
    for (int r = 0; r < kReads; ++r) {
#pragma unroll
      for (int k = 0; k < VEC_IN; ++k) staged[read_p + k][read_c + r * kChannelsPerPass] = packs[r].v[k];
    }
    __syncthreads();
    // (the staged entries outside the tensor hold garbage and are never written out)
    T* dst = out + (b * HW + p0 + write_p) * C + c0 + write_c;
    const bool write_c_ok = c0 + write_c < C;
#pragma unroll
    for (int w = 0; w < kWrites; ++w) {
      if (write_c_ok && p0 + write_p + w * kPixelsPerPass < HW) {
        T values[VEC_OUT];
#pragma unroll
        for (int k = 0; k < VEC_OUT; ++k) values[k] = staged[write_p + w * kPixelsPerPass][write_c + k];
        layout_store(dst + w * kPixelsPerPass * C, values);
      }
    }
    __syncthreads();  // the next tile's reads overwrite `staged`
  }
}
