// Layouts for the fused kernels: one kernel body, SIMD across rows or along rows.
//
// Every projection reduces over the last dimension of a [rows, d] tensor and then maps each
// element with per-row scalars. A kernel body is written once, as a generic lambda over a
// layout L, in terms of "columns" (vectors of W = Vectorized<T>::size() lanes) and per-row
// values (vectors too):
//
//   TileLayout (d < kRowModeMinD = 4W): W rows at once, transposed into scratch; column j holds
//     element j of W rows, a per-row value is one lane per row, and a sum over the row is a plain
//     vector sum over the d columns. A partial last tile is padded with copies of its last row.
//   RowLayout (d >= kRowModeMinD): one row at a time, copied into scratch; column j holds
//     elements [jW, jW + W) of the row (the tail zero-padded), per-row values are broadcast, and
//     row sums end with a horizontal reduction.
//
// Bodies load inputs with L.load, compute on L.col / L.set_col, mask reduction terms with
// L.keep(j, x, fill) (padding lanes of the tail column in row mode; a no-op for tiles), finish
// reductions with L.sum / L.max, and write results with L.store / L.put_row.
//
// With AVX-512 a full tile also offers its natural layout (L.natural()): the tile's W rows are d
// whole vectors of the tensor (L.natural_ptr(X, k)), L.spread(v, k) puts per-row values at
// their rows' lanes of vector k (a permute), and L.gather_col(b, j) takes column j of W
// row-major rows in scratch. Elementwise steps can then run without transposes (gathers and
// scatters cost several vector operations each here), with row sums taken from scratch
// (sum_cols: gathers of columns for short rows, row vectors folded pairwise for longer ones).
// for_each_row_group hands a body several blocks at once, to overlap their dependency chains.
#pragma once

#include <ATen/Parallel.h>
#include <ATen/cpu/vec/functional.h>
#include <ATen/cpu/vec/vec.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#include "vmath.h"  // PL_ALWAYS_INLINE

namespace projection_layers {

using at::vec::Vectorized;

template <typename T>
constexpr int lanes() {
  return Vectorized<T>::size();
}

template <typename T>
constexpr int64_t kRowModeMinD = 4 * lanes<T>();  // measured: row mode pays off from ~4 columns

// lane-wise select: mask lanes are all-ones (true) or zero, as the comparison operators return
template <typename T>
inline Vectorized<T> select(const Vectorized<T>& mask, const Vectorized<T>& a,
                            const Vectorized<T>& b) {
  return Vectorized<T>::blendv(b, a, mask);
}

template <typename T>
inline Vectorized<T> all_true() {
  const Vectorized<T> zero(T(0));
  return zero == zero;
}

// Kahan-compensated lane-wise sum (built without -ffast-math, so the compensation is kept)
template <typename T>
struct CompensatedSum {
  Vectorized<T> sum{T(0)}, carry{T(0)};
  void add(const Vectorized<T>& x) {
    const Vectorized<T> y = x - carry;
    const Vectorized<T> t = sum + y;
    carry = (t - sum) - y;
    sum = t;
  }
};

template <typename T>
struct TileLayout {
  using V = Vectorized<T>;
  static constexpr int W = lanes<T>();
  int64_t d = 0;
  int64_t r0 = 0;
  int nr = 0;
  // AVX-512: for full tiles, element e of the tile in row-major order is scratch entry
  // store_index[e] (column-major); store() then gathers from scratch (L1) and writes whole
  // vectors, which costs less than scattering into the tensor. Null: scatter.
  const int32_t* store_index = nullptr;
  // AVX-512, full tiles: lane l of the tile's k-th whole vector (row-major) lies in row
  // (k W + l) / d; spread() puts per-row values there, so that elementwise steps can run on the
  // tensor's own layout (no transposes). Null: natural() is false.
  const at::vec::int_same_size_t<T>* spread_index = nullptr;

  bool natural() const { return spread_index != nullptr && nr == W; }
  // elements [k W, k W + W) of the tile in X (row-major)
  const T* natural_ptr(const T* X, int64_t k) const { return X + r0 * d + k * W; }
  T* natural_ptr(T* X, int64_t k) const { return X + r0 * d + k * W; }
  V spread(const V& per_row, int64_t k) const {
    if (d == 1) return per_row;  // lane l is row l
#if defined(CPU_CAPABILITY_AVX512)
    const __m512i index = _mm512_loadu_si512(spread_index + k * W);
    if constexpr (sizeof(T) == 4) {
      return _mm512_permutexvar_ps(index, per_row);
    } else {
      return _mm512_permutexvar_pd(index, per_row);
    }
#else
    return per_row;  // unreachable: natural() is false
#endif
  }
  // the tile's column j from W row-major rows of d at b (a gather; b may be scratch)
  V gather_col(const T* b, int64_t j) const {
    if (d == 1) return V::loadu(b);
    using I = at::vec::int_same_size_t<T>;
    const auto index = Vectorized<I>::arange(0, static_cast<I>(d));
    return at::vec::gather<sizeof(T)>(b + j, index);
  }

  // per-row sums of the tile's W row-major rows of d at b (scratch). Short rows (d < 2W): one
  // gather per column, in the transposed path's order. Longer ones: fold_rows. Forced inline:
  // GCC called it out of line from the KL kernels otherwise, spilling around the call (perf put
  // the call at 12% of a layer's forward and backward at d = 6).
  PL_ALWAYS_INLINE V sum_cols(const T* b) const {
    if (d == 1) return V::loadu(b);
#if defined(CPU_CAPABILITY_AVX512)
    if (d >= 2 * W) return fold_rows(b);
#endif
    V acc(T(0));
    for (int64_t j = 0; j < d; ++j) acc = acc + gather_col(b, j);
    return acc;
  }
#if defined(CPU_CAPABILITY_AVX512)
  // sum_cols for d >= 2W: each row's vectors added up (the last one masked), then the W row
  // vectors folded pairwise (pair_sum) into one whose lane r is row r's sum. d gathers cost more
  // from d = 2W on (KL backward at 10,000 rows, float32, us: d = 32 646 vs 747, d = 48 953 vs
  // 1104; forward d = 64 1660 vs 2564 with the KL forward in tiles there; at d = 2 and 6 the fold
  // was 10-100% slower). It adds in another order than the transposed path, which a partial
  // last tile takes: a row there may differ from the same row in a full tile by rounding.
  V fold_rows(const T* b) const {
    std::array<V, W> v;
    const int64_t full = d / W, tail = d % W;
    for (int r = 0; r < W; ++r) {
      const T* row = b + r * d;
      V acc = tail ? V::loadu(row + full * W, tail) : V(T(0));  // masked: zeros past the row
      for (int64_t c = 0; c < full; ++c) acc = acc + V::loadu(row + c * W);
      v[r] = acc;
    }
    for (int n = W; n > 1; n /= 2)
      for (int i = 0; i < n / 2; ++i) v[i] = pair_sum(v[2 * i], v[2 * i + 1]);
    return v[0];
  }
  // lane k of the result: lanes 2k and 2k + 1 of [a, b] (2W lanes) added; so lanes [0, W/2)
  // hold a's adjacent pairs summed and lanes [W/2, W) b's
  static V pair_sum(const V& a, const V& b) {
    if constexpr (sizeof(T) == 4) {
      const __m512i even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26,
                                             28, 30);
      const __m512i odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27,
                                            29, 31);
      return V(_mm512_permutex2var_ps(a, even, b)) + V(_mm512_permutex2var_ps(a, odd, b));
    } else {
      const __m512i even = _mm512_setr_epi64(0, 2, 4, 6, 8, 10, 12, 14);
      const __m512i odd = _mm512_setr_epi64(1, 3, 5, 7, 9, 11, 13, 15);
      return V(_mm512_permutex2var_pd(a, even, b)) + V(_mm512_permutex2var_pd(a, odd, b));
    }
  }
#endif

  int64_t cols() const { return d; }
  T* buf(T* scratch, int k) const { return scratch + k * d * W; }
  V col(const T* b, int64_t j) const { return V::loadu(b + j * W); }
  void set_col(T* b, int64_t j, const V& v) const { v.store(b + j * W); }
  V keep(int64_t, const V& x, T) const { return x; }
  V sum(const V& acc) const { return acc; }
  V max(const V& acc) const { return acc; }

  V row(const T* x) const {
    if (nr == W) return V::loadu(x + r0);
    alignas(64) T tmp[W];
    for (int k = 0; k < W; ++k) tmp[k] = x[r0 + std::min(k, nr - 1)];
    return V::loadu(tmp);
  }
  void put_row(const V& v, T* x) const { v.store(x + r0, nr); }

  // rows [r0, r0 + nr) of X (row stride d) into b, column-major (a partial tile repeats its last
  // row, so `fill` is not needed)
  void load(const T* X, T* b, T /*fill*/ = T(0)) const {
    const T* base = X + r0 * d;
    if (nr == W) {
      if (d == 1) {
        V::loadu(base).store(b);
        return;
      }
      using I = at::vec::int_same_size_t<T>;
      const auto index = Vectorized<I>::arange(0, static_cast<I>(d));
      for (int64_t j = 0; j < d; ++j) at::vec::gather<sizeof(T)>(base + j, index).store(b + j * W);
      return;
    }
    for (int k = 0; k < W; ++k) {
      const T* row = base + std::min(k, nr - 1) * d;
      for (int64_t j = 0; j < d; ++j) b[j * W + k] = row[j];
    }
  }

  void store(const T* b, T* X) const {
    T* base = X + r0 * d;
    if (d == 1) {
      V::loadu(b).store(base, nr);
      return;
    }
#if defined(CPU_CAPABILITY_AVX512)
    if (nr == W && store_index != nullptr) {
      for (int64_t k = 0; k < d; ++k) {
        if constexpr (sizeof(T) == 4) {
          const __m512i index = _mm512_loadu_si512(store_index + k * W);
          _mm512_storeu_ps(base + k * W, _mm512_i32gather_ps(index, b, 4));
        } else {
          const __m256i index =
              _mm256_loadu_si256(reinterpret_cast<const __m256i*>(store_index + k * W));
          _mm512_storeu_pd(base + k * W, _mm512_i32gather_pd(index, b, 8));
        }
      }
      return;
    }
    if (nr == W) {
      if constexpr (sizeof(T) == 4) {
        const __m512i index = _mm512_mullo_epi32(
            _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
            _mm512_set1_epi32(static_cast<int>(d)));
        for (int64_t j = 0; j < d; ++j)
          _mm512_i32scatter_ps(base + j, index, _mm512_loadu_ps(b + j * W), 4);
      } else {
        const __m512i index =
            _mm512_mullo_epi64(_mm512_set_epi64(7, 6, 5, 4, 3, 2, 1, 0), _mm512_set1_epi64(d));
        for (int64_t j = 0; j < d; ++j)
          _mm512_i64scatter_pd(base + j, index, _mm512_loadu_pd(b + j * W), 8);
      }
      return;
    }
#endif
    for (int k = 0; k < nr; ++k)
      for (int64_t j = 0; j < d; ++j) base[k * d + j] = b[j * W + k];
  }
};

template <typename T>
struct RowLayout {
  using V = Vectorized<T>;
  static constexpr int W = lanes<T>();
  int64_t d = 0;
  int64_t n_cols = 0;
  int tail = W;  // valid lanes of the last column
  V tail_mask = all_true<T>();
  int64_t r = 0;

  explicit RowLayout(int64_t d_) : d(d_), n_cols((d_ + W - 1) / W) {
    tail = static_cast<int>(d - (n_cols - 1) * W);
    alignas(64) T m[W];
    const V ones = all_true<T>();
    alignas(64) T one_bits[W];
    ones.store(one_bits);
    for (int k = 0; k < W; ++k) m[k] = k < tail ? one_bits[k] : T(0);
    tail_mask = V::loadu(m);
  }

  int64_t cols() const { return n_cols; }
  T* buf(T* scratch, int k) const { return scratch + k * n_cols * W; }
  V col(const T* b, int64_t j) const { return V::loadu(b + j * W); }
  void set_col(T* b, int64_t j, const V& v) const { v.store(b + j * W); }
  V keep(int64_t j, const V& x, T fill) const {
    return (j == n_cols - 1 && tail < W) ? select(tail_mask, x, V(fill)) : x;
  }
  // horizontal reductions, pairwise over the lanes (lane k + W/2 into lane k, then W/4, ...),
  // the result in every lane. With AVX2/AVX-512 a butterfly of in-register shuffles (the
  // store-and-reload of the generic version cost more than a row's arithmetic at d = 64); the
  // same pairing, so the same rounding, as the generic fallback.
  V sum(const V& acc) const { return butterfly(acc, [](auto a, auto b) { return a + b; }); }
  V max(const V& acc) const {  // NaN-propagating, as at::vec::maximum
    return butterfly(acc, [](auto a, auto b) { return at::vec::maximum(a, b); });
  }
  template <typename Op>
  static V butterfly(const V& acc, const Op& op) {
#if defined(CPU_CAPABILITY_AVX512)
    if constexpr (sizeof(T) == 4) {
      __m512 x = acc;
      x = op(V(x), V(_mm512_shuffle_f32x4(x, x, _MM_SHUFFLE(1, 0, 3, 2))));
      x = op(V(x), V(_mm512_shuffle_f32x4(x, x, _MM_SHUFFLE(2, 3, 0, 1))));
      x = op(V(x), V(_mm512_permute_ps(x, _MM_SHUFFLE(1, 0, 3, 2))));
      return op(V(x), V(_mm512_permute_ps(x, _MM_SHUFFLE(2, 3, 0, 1))));
    } else {
      __m512d x = acc;
      x = op(V(x), V(_mm512_shuffle_f64x2(x, x, _MM_SHUFFLE(1, 0, 3, 2))));
      x = op(V(x), V(_mm512_shuffle_f64x2(x, x, _MM_SHUFFLE(2, 3, 0, 1))));
      return op(V(x), V(_mm512_permute_pd(x, 0x55)));
    }
#elif defined(CPU_CAPABILITY_AVX2)
    if constexpr (sizeof(T) == 4) {
      __m256 x = acc;
      x = op(V(x), V(_mm256_permute2f128_ps(x, x, 1)));
      x = op(V(x), V(_mm256_permute_ps(x, _MM_SHUFFLE(1, 0, 3, 2))));
      return op(V(x), V(_mm256_permute_ps(x, _MM_SHUFFLE(2, 3, 0, 1))));
    } else {
      __m256d x = acc;
      x = op(V(x), V(_mm256_permute2f128_pd(x, x, 1)));
      return op(V(x), V(_mm256_permute_pd(x, 0x5)));
    }
#else
    alignas(64) T x[W];
    acc.store(x);
    alignas(64) T t[W];
    for (int w = W / 2; w > 0; w /= 2)
      for (int k = 0; k < w; ++k) {
        op(V(x[k]), V(x[k + w])).store(t);  // (the generic Vectorized has no operator[])
        x[k] = t[0];
      }
    return V(x[0]);
#endif
  }
  V row(const T* x) const { return V(x[r]); }
  // a row has no natural layout of its own (see TileLayout): natural() is false, and the rest
  // exists only so that bodies written for both layouts compile; it is never called
  bool natural() const { return false; }
  const T* natural_ptr(const T* X, int64_t) const { return X; }
  T* natural_ptr(T* X, int64_t) const { return X; }
  V spread(const V& v, int64_t) const { return v; }
  V gather_col(const T* b, int64_t) const { return V::loadu(b); }
  V sum_cols(const T* b) const { return V::loadu(b); }
  void put_row(const V& v, T* x) const {
    alignas(64) T tmp[W];
    v.store(tmp);
    x[r] = tmp[0];
  }
  // the row into b; the tail lanes get `fill` (pick a value the body can compute with safely)
  // (vector copies: a libc memcpy call per row and buffer cost more than the row's arithmetic)
  void load(const T* X, T* b, T fill = T(0)) const {
    const T* src = X + r * d;
    const int64_t full = tail == W ? n_cols : n_cols - 1;
    for (int64_t j = 0; j < full; ++j) V::loadu(src + j * W).store(b + j * W);
    if (full < n_cols) {
      alignas(64) T t[W];
      for (int k = 0; k < W; ++k) t[k] = k < tail ? src[full * W + k] : fill;
      V::loadu(t).store(b + full * W);
    }
  }
  void store(const T* b, T* X) const {
    T* dst = X + r * d;
    const int64_t full = tail == W ? n_cols : n_cols - 1;
    for (int64_t j = 0; j < full; ++j) V::loadu(b + j * W).store(dst + j * W);
    if (full < n_cols) V::loadu(b + full * W).store(dst + full * W, tail);
  }
};

// The index tables of TileLayout for rows of d (AVX-512; empty elsewhere), built once per call
// by either driver: store_index (element e = r d + j of a tile in row-major order is scratch
// entry j W + r) and spread_index (entry e lies in row r).
template <typename T>
struct TileTables {
  using I = at::vec::int_same_size_t<T>;
  std::vector<int32_t> store_index;
  std::vector<I> spread_index;

  explicit TileTables(int64_t d) {
#if defined(CPU_CAPABILITY_AVX512)
    constexpr int W = lanes<T>();
    store_index.resize(static_cast<size_t>(d * W));
    spread_index.resize(static_cast<size_t>(d * W));
    for (int64_t r = 0; r < W; ++r)  // no division: this runs at every kernel call
      for (int64_t j = 0; j < d; ++j) {
        store_index[r * d + j] = static_cast<int32_t>(j * W + r);
        spread_index[r * d + j] = static_cast<I>(r);
      }
#else
    (void)d;
#endif
  }
  void attach(TileLayout<T>& L) const {
    if (store_index.empty()) return;
    L.store_index = store_index.data();
    L.spread_index = spread_index.data();
  }
};

// Runs body(L, scratch) over all rows of a [rows, d] problem in the layout chosen by d, in
// parallel chunks; scratch holds n_buffers buffers (L.buf(scratch, k)) for the calling thread.
template <typename T, typename Body>
inline void for_each_row_block(int64_t rows, int64_t d, int n_buffers, const Body& body) {
  constexpr int W = lanes<T>();
  if (rows == 0) return;
  if (d < kRowModeMinD<T>) {
    const int64_t n_tiles = (rows + W - 1) / W;
    const int64_t grain = std::max<int64_t>(1, 32768 / (W * std::max<int64_t>(d, 1)));
    at::parallel_for(0, n_tiles, grain, [&](int64_t t0, int64_t t1) {
      std::vector<T> scratch(static_cast<size_t>(n_buffers) * std::max<int64_t>(d, 1) * W);
      TileLayout<T> L;
      L.d = d;
      const TileTables<T> tables(d);
      tables.attach(L);
      for (int64_t t = t0; t < t1; ++t) {
        L.r0 = t * W;
        L.nr = static_cast<int>(std::min<int64_t>(W, rows - L.r0));
        body(L, scratch.data());
      }
    });
    return;
  }
  const int64_t grain = std::max<int64_t>(1, 32768 / d);
  at::parallel_for(0, rows, grain, [&](int64_t q0, int64_t q1) {
    RowLayout<T> L(d);
    std::vector<T> scratch(static_cast<size_t>(n_buffers) * L.cols() * W);
    for (int64_t q = q0; q < q1; ++q) {
      L.r = q;
      body(L, scratch.data());
    }
  });
}

// for_each_row_block, but the body gets a group of up to kGroup consecutive blocks (tiles of W
// rows, or rows) at once, body(Ls, scratch, count) with Ls[k] and scratch[k] (n_buffers buffers,
// L.buf(scratch[k], i)) for k < count, and tiles for d < row_mode_min_d. A body that runs each
// of its steps over the whole group puts independent dependency chains next to each other, so
// the CPU overlaps them (a block's chain of reductions and transcendentals is latency-bound for
// short rows). A group's scratch is kept within kGroupBytes (fewer blocks for long rows).
constexpr int kGroup = 4;
constexpr int64_t kGroupBytes = 32768;

template <typename T, typename Body>
inline void for_each_row_group(int64_t rows, int64_t d, int n_buffers, int64_t row_mode_min_d,
                               const Body& body) {
  constexpr int W = lanes<T>();
  if (rows == 0) return;
  const bool tiles = d < row_mode_min_d;
  const int64_t n_units = tiles ? (rows + W - 1) / W : rows;
  const int64_t unit_elems =  // one block's scratch
      static_cast<int64_t>(n_buffers) * (tiles ? std::max<int64_t>(d, 1) : (d + W - 1) / W) * W;
  const int group = static_cast<int>(std::clamp<int64_t>(
      kGroupBytes / (unit_elems * static_cast<int64_t>(sizeof(T))), 1, kGroup));
  const int64_t n_groups = (n_units + group - 1) / group;
  const int64_t grain = std::max<int64_t>(
      1, 32768 / (group * (tiles ? W * std::max<int64_t>(d, 1) : d)));
  at::parallel_for(0, n_groups, grain, [&](int64_t g0, int64_t g1) {
    std::vector<T> scratch(static_cast<size_t>(group * unit_elems));
    std::array<T*, kGroup> sc{};
    for (int k = 0; k < group; ++k) sc[k] = scratch.data() + k * unit_elems;
    if (tiles) {
      std::array<TileLayout<T>, kGroup> Ls{};
      const TileTables<T> tables(d);
      for (auto& L : Ls) {
        L.d = d;
        tables.attach(L);
      }
      for (int64_t g = g0; g < g1; ++g) {
        int count = 0;
        for (int64_t t = g * group; t < std::min(n_units, (g + 1) * group); ++t, ++count) {
          Ls[count].r0 = t * W;
          Ls[count].nr = static_cast<int>(std::min<int64_t>(W, rows - t * W));
        }
        body(Ls.data(), sc.data(), count);
      }
    } else {
      std::vector<RowLayout<T>> Ls(kGroup, RowLayout<T>(d));
      for (int64_t g = g0; g < g1; ++g) {
        int count = 0;
        for (int64_t q = g * group; q < std::min(n_units, (g + 1) * group); ++q, ++count)
          Ls[count].r = q;
        body(Ls.data(), sc.data(), count);
      }
    }
  });
}

}  // namespace projection_layers
