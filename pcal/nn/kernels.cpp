// pcal's compiled sparse-convolution kernels (AVX2 + FMA; built once per instruction set).
//
// A convolution's pairs (src j, dst i, offset k) say out[i] += feats[j] @ weight[k]. The
// pairs come in segments, one per offset, as pcal's PairPlan holds them.
//
// offset_pairs(keys, order, deltas) finds a submanifold kernel map's pairs: per offset, the
// voxels whose packed key plus the offset's is another voxel's key (see below).
//
// tile_pairs(src, dst, bounds, rows, tile) orders the pairs by tile of `tile` destination
// rows, and within a tile by segment: ptr[t * S + s] .. ptr[t * S + s + 1] are the pairs of
// tile t and segment s. One destination row has at most one pair per segment (checked).
//
// neighbour_sum(feats, weight, src, dst, ptr, seg_k, tile, base) is base + the pairs' sum:
// each free thread takes the next whole tile (no two write one row), and a tile's rows stay in
// cache while its segments pass over them. The pairs of one segment are taken R at a time: the
// weight's row is loaded once for the R of them, and their sums stay in vector registers over
// the input channels. A row's sum is taken in one order (segments, then channels) whatever
// the thread count. The forward of a convolution is neighbour_sum over its outputs' tiles, the
// gradient of its input is neighbour_sum over its inputs' tiles with the transposed weights.
//
// neighbour_weight_grad(feats, grad, src, dst, bounds, seg_k, offsets) is, per offset k, the
// sum over its pairs of outer(feats[src], grad[dst]): threads take items of 4,096 pairs, each
// summed into its own block, and the blocks are added in order, whatever the thread count.
//
// batch_norm_forward / batch_norm_backward: a batch norm in training over the voxels'
// features (N, C), in passes over the rows (torch's CPU batch norm takes each channel apart,
// striding over the rows), with the ReLU after it fused where asked.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <immintrin.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

// body(i) for every i in [0, n) on torch's threads, each item taken by the next free thread (for
// items of uneven work: a static split of a sum's tiles left one thread idle for up to a
// quarter of a call). Nothing in body may throw.
template <typename Body>
void parallel_items(int64_t n, const Body& body) {
  const int threads = at::get_num_threads();
  if (n <= 1 || threads == 1 || at::in_parallel_region()) {
    for (int64_t i = 0; i < n; ++i) body(i);
    return;
  }
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
  for (int64_t i = 0; i < n; ++i) body(i);
}

// acc[r] (CW vectors from a[r]) += x[r][c] * w[c] over the channels c: R rows of one offset.
template <int CW, int R>
inline void rows_block(const float* const* x, float* const* a, const float* w, int64_t ci,
                       int64_t co) {
  __m256 acc[R][CW];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < CW; ++v) acc[r][v] = _mm256_loadu_ps(a[r] + 8 * v);
  for (int64_t c = 0; c < ci; ++c) {
    __m256 wv[CW];
#pragma GCC unroll 4
    for (int v = 0; v < CW; ++v) wv[v] = _mm256_loadu_ps(w + c * co + 8 * v);
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const __m256 b = _mm256_broadcast_ss(x[r] + c);
#pragma GCC unroll 4
      for (int v = 0; v < CW; ++v) acc[r][v] = _mm256_fmadd_ps(b, wv[v], acc[r][v]);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < CW; ++v) _mm256_storeu_ps(a[r] + 8 * v, acc[r][v]);
}

constexpr int64_t kAhead = 16;  // pairs ahead whose input rows are prefetched

// Every cache line of a row of `width` floats, on its way to the L1 cache.
inline void prefetch_row(const float* row, int64_t width) {
  for (int64_t i = 0; i < width; i += 16)
    _mm_prefetch(reinterpret_cast<const char*>(row + i), _MM_HINT_T0);
}

// The pairs [p, p + n) (n < R) of one segment, a block of n rows, columns [col, col + 8 * CW).
template <int CW, int R>
void tail_block(const float* feats, int64_t ci, const float* w, int64_t co, const int32_t* src,
                const int32_t* dst, int64_t p, int64_t n, int64_t col, float* out) {
  if constexpr (R > 1) {
    if (n == R - 1) {
      const float* x[R - 1];
      float* a[R - 1];
      for (int r = 0; r < R - 1; ++r) {
        x[r] = feats + static_cast<int64_t>(src[p + r]) * ci;
        a[r] = out + static_cast<int64_t>(dst[p + r]) * co + col;
      }
      rows_block<CW, R - 1>(x, a, w + col, ci, co);
    } else {
      tail_block<CW, R - 1>(feats, ci, w, co, src, dst, p, n, col, out);
    }
  }
}

// The pairs [lo, hi) of one segment (weight w, ci x co): for each CW vectors of columns (the
// weight's columns stay in the L1 cache), the pairs R at a time, then the last n < R as a
// block of n.
template <int CW, int R>
void segment_sum(const float* feats, int64_t ci, const float* w, int64_t co,
                 const int32_t* src, const int32_t* dst, int64_t lo, int64_t hi, float* out) {
  const float* x[R];
  float* a[R];
  for (int64_t col = 0; col < co; col += 8 * CW) {
    int64_t p = lo;
    for (; p + R <= hi; p += R) {
      for (int r = 0; r < R; ++r) {
        x[r] = feats + static_cast<int64_t>(src[p + r]) * ci;
        a[r] = out + static_cast<int64_t>(dst[p + r]) * co + col;
        if (col == 0 && p + kAhead + r < hi)  // the rows of a later block, on their way
          _mm_prefetch(reinterpret_cast<const char*>(
                           feats + static_cast<int64_t>(src[p + kAhead + r]) * ci),
                       _MM_HINT_T0);
      }
      rows_block<CW, R>(x, a, w + col, ci, co);
    }
    tail_block<CW, R>(feats, ci, w, co, src, dst, p, hi - p, col, out);
  }
}

// Any width: one pair at a time, no vectors spelled out.
void segment_sum_any(const float* feats, int64_t ci, const float* w, int64_t co,
                     const int32_t* src, const int32_t* dst, int64_t lo, int64_t hi,
                     float* out) {
  for (int64_t p = lo; p < hi; ++p) {
    const float* x = feats + static_cast<int64_t>(src[p]) * ci;
    float* a = out + static_cast<int64_t>(dst[p]) * co;
    for (int64_t c = 0; c < ci; ++c)
      for (int64_t j = 0; j < co; ++j) a[j] += x[c] * w[c * co + j];
  }
}

using SegmentFn = void (*)(const float*, int64_t, const float*, int64_t, const int32_t*,
                           const int32_t*, int64_t, int64_t, float*);

// The blocking for `co` output channels: CW vectors a pass, R rows (R * CW + CW + 1 <= 16
// registers).
SegmentFn segment_for(int64_t co) {
  if (co % 24 == 0) return segment_sum<3, 4>;
  if (co % 16 == 0) return segment_sum<2, 6>;
  if (co % 8 == 0) return segment_sum<1, 8>;
  return segment_sum_any;
}

void check_pairs(const at::Tensor& src, const at::Tensor& dst, const char* op) {
  TORCH_CHECK(src.scalar_type() == at::kInt && dst.scalar_type() == at::kInt &&
                  src.dim() == 1 && src.sizes() == dst.sizes(),
              op, ": src and dst are int32 vectors of one length");
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> tile_pairs(const at::Tensor& src,
                                                          const at::Tensor& dst,
                                                          const at::Tensor& bounds,
                                                          int64_t rows, int64_t tile) {
  TORCH_CHECK(src.scalar_type() == at::kLong && dst.scalar_type() == at::kLong &&
                  bounds.scalar_type() == at::kLong && src.sizes() == dst.sizes(),
              "tile_pairs: int64 src, dst and bounds");
  TORCH_CHECK(tile > 0 && rows >= 0, "tile_pairs: a positive tile");
  const at::Tensor s = src.contiguous(), d = dst.contiguous(), b = bounds.contiguous();
  const int64_t segments = b.numel() - 1, tiles = (rows + tile - 1) / tile;
  const int64_t* sp = s.data_ptr<int64_t>();
  const int64_t* dp = d.data_ptr<int64_t>();
  const int64_t* bp = b.data_ptr<int64_t>();
  TORCH_CHECK(segments >= 0 && bp[0] == 0 && bp[segments] == s.numel(),
              "tile_pairs: bounds span the pairs");
  at::Tensor ptr = at::zeros({tiles * segments + 1}, s.options());
  int64_t* pp = ptr.data_ptr<int64_t>();
  // a row's tile: a shift where the tile is a power of two (as pcal's are), else a division
  const bool pow2 = (tile & (tile - 1)) == 0;
  const int shift = pow2 ? __builtin_ctzll(static_cast<uint64_t>(tile)) : 0;
  const auto tile_of = [=](int64_t row) { return pow2 ? row >> shift : row / tile; };
  // threads take whole segments: a segment's counts (t * S + g) are its own
  at::parallel_for(0, segments, 1, [&](int64_t first, int64_t last) {
    std::vector<int32_t> seen(rows, -1);  // the last segment that wrote each row
    std::vector<int64_t> count(tiles);
    for (int64_t g = first; g < last; ++g) {
      std::fill(count.begin(), count.end(), 0);
      bool valid = true;
      for (int64_t p = bp[g]; p < bp[g + 1]; ++p) {
        const int64_t row = dp[p];
        if (row < 0 || row >= rows || seen[row] == g) {
          valid = false;
          break;
        }
        seen[row] = static_cast<int32_t>(g);
        ++count[tile_of(row)];
      }
      TORCH_CHECK(valid, "tile_pairs: a destination out of range, or two pairs of one row in "
                  "one segment");
      for (int64_t t = 0; t < tiles; ++t) pp[t * segments + g + 1] = count[t];
    }
  });
  for (int64_t i = 0; i < tiles * segments; ++i) pp[i + 1] += pp[i];
  at::Tensor src_out = at::empty({s.numel()}, s.options().dtype(at::kInt));
  at::Tensor dst_out = at::empty({s.numel()}, s.options().dtype(at::kInt));
  int32_t* so = src_out.data_ptr<int32_t>();
  int32_t* dout = dst_out.data_ptr<int32_t>();
  at::parallel_for(0, segments, 1, [&](int64_t first, int64_t last) {
    std::vector<int64_t> next(tiles);  // where each tile's next pair of the segment goes
    for (int64_t g = first; g < last; ++g) {
      for (int64_t t = 0; t < tiles; ++t) next[t] = pp[t * segments + g];
      for (int64_t p = bp[g]; p < bp[g + 1]; ++p) {
        const int64_t at = next[tile_of(dp[p])]++;
        so[at] = static_cast<int32_t>(sp[p]);
        dout[at] = static_cast<int32_t>(dp[p]);
      }
    }
  });
  return {src_out, dst_out, ptr};
}

// offset_pairs(keys, order, deltas): per key delta d (an offset's), the pairs of sorted positions
// (i, j) with keys[j] == keys[i] + d, found in one merge of the sorted keys with the queries
// keys[i] + d (sorted as well): outputs order[i] and inputs order[j] in the order of i, each
// delta's after the one before, and the count of each delta's pairs.
std::tuple<at::Tensor, at::Tensor, at::Tensor> offset_pairs(const at::Tensor& keys,
                                                            const at::Tensor& order,
                                                            const at::Tensor& deltas) {
  TORCH_CHECK(keys.scalar_type() == at::kLong && order.scalar_type() == at::kLong &&
                  deltas.scalar_type() == at::kLong && keys.dim() == 1 &&
                  keys.sizes() == order.sizes(),
              "offset_pairs: int64 sorted keys (N,), their order (N,) and key deltas");
  const at::Tensor k = keys.contiguous(), o = order.contiguous(), d = deltas.contiguous();
  const int64_t n = k.numel(), offsets = d.numel();
  const int64_t* kp = k.data_ptr<int64_t>();
  const int64_t* op = o.data_ptr<int64_t>();
  const int64_t* dp = d.data_ptr<int64_t>();
  for (int64_t i = 1; i < n; ++i)
    TORCH_CHECK(kp[i - 1] < kp[i], "offset_pairs: the keys are not sorted and unique");
  std::vector<std::vector<int64_t>> outs(offsets), ins(offsets);
  at::parallel_for(0, offsets, 1, [&](int64_t first, int64_t last) {
    for (int64_t g = first; g < last; ++g) {
      int64_t j = 0;
      for (int64_t i = 0; i < n; ++i) {
        const int64_t query = kp[i] + dp[g];
        while (j < n && kp[j] < query) ++j;
        if (j == n) break;  // every later query is past the last key
        if (kp[j] == query) {
          outs[g].push_back(op[i]);
          ins[g].push_back(op[j]);
        }
      }
    }
  });
  at::Tensor counts = at::empty({offsets}, k.options());
  int64_t* cp = counts.data_ptr<int64_t>();
  int64_t total = 0;
  for (int64_t g = 0; g < offsets; ++g) total += cp[g] = static_cast<int64_t>(outs[g].size());
  at::Tensor out_t = at::empty({total}, k.options()), in_t = at::empty({total}, k.options());
  int64_t* outp = out_t.data_ptr<int64_t>();
  int64_t* inp = in_t.data_ptr<int64_t>();
  for (int64_t g = 0; g < offsets; ++g) {
    outp = std::copy(outs[g].begin(), outs[g].end(), outp);
    inp = std::copy(ins[g].begin(), ins[g].end(), inp);
  }
  return {out_t, in_t, counts};
}

at::Tensor neighbour_sum(const at::Tensor& feats, const at::Tensor& weight,
                         const at::Tensor& src, const at::Tensor& dst, const at::Tensor& ptr,
                         const at::Tensor& seg_k, int64_t tile, int64_t rows,
                         const std::optional<at::Tensor>& base) {
  TORCH_CHECK(feats.scalar_type() == at::kFloat && weight.scalar_type() == at::kFloat &&
                  feats.dim() == 2 && weight.dim() == 3 && weight.size(1) == feats.size(1),
              "neighbour_sum: float32 feats (N, Ci) and weight (K, Ci, Co)");
  const int64_t ci = feats.size(1), co = weight.size(2);
  TORCH_CHECK(!base || (base->scalar_type() == at::kFloat && base->dim() == 2 &&
                        base->size(0) == rows && base->size(1) == co),
              "neighbour_sum: a float32 base (rows, Co)");
  check_pairs(src, dst, "neighbour_sum");
  const int64_t segments = seg_k.numel(), tiles = (rows + tile - 1) / tile;
  TORCH_CHECK(ptr.numel() == tiles * segments + 1, "neighbour_sum: ptr does not match");
  const at::Tensor f = feats.contiguous(), w = weight.contiguous();
  const at::Tensor k = seg_k.to(at::kLong).contiguous(), pt = ptr.contiguous();
  // each tile's rows start from the base (or zero) in the thread that sums them: no pass
  // over the whole output before
  at::Tensor out = at::empty({rows, co}, f.options());
  const at::Tensor b = base ? base->contiguous() : at::Tensor();
  const float* bp = base ? b.data_ptr<float>() : nullptr;
  const float* fp = f.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  const int32_t* sp = src.data_ptr<int32_t>();
  const int32_t* dp = dst.data_ptr<int32_t>();
  const int64_t* pp = pt.data_ptr<int64_t>();
  const int64_t* kp = k.data_ptr<int64_t>();
  float* op = out.data_ptr<float>();
  const SegmentFn fn = segment_for(co);
  parallel_items(tiles, [&](int64_t t) {
    const int64_t start = t * tile * co;
    const int64_t size = (std::min(rows, (t + 1) * tile) - t * tile) * co;
    if (bp)
      std::copy(bp + start, bp + start + size, op + start);
    else
      std::fill(op + start, op + start + size, 0.0f);
    for (int64_t g = 0; g < segments; ++g)
      fn(fp, ci, wp + kp[g] * ci * co, co, sp, dp, pp[t * segments + g],
         pp[t * segments + g + 1], op);
  });
  return out;
}

// out[r] (CW vectors, rows r < valid) += sum over the n pairs of xs[p][c + r] * gs[p][col..],
// the sums kept in registers over the pairs.
template <int CW, int RC>
inline void grad_block(const float* const* xs, int64_t c, const float* const* gs, int64_t col,
                       int64_t co, int64_t n, float* out, int64_t valid) {
  __m256 acc[RC][CW];
#pragma GCC unroll 8
  for (int r = 0; r < RC; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < CW; ++v) acc[r][v] = _mm256_setzero_ps();
  for (int64_t p = 0; p < n; ++p) {
    const float* x = xs[p] + c;
    __m256 gv[CW];
#pragma GCC unroll 4
    for (int v = 0; v < CW; ++v) gv[v] = _mm256_loadu_ps(gs[p] + col + 8 * v);
#pragma GCC unroll 8
    for (int r = 0; r < RC; ++r) {
      const __m256 b = _mm256_broadcast_ss(x + r);
#pragma GCC unroll 4
      for (int v = 0; v < CW; ++v) acc[r][v] = _mm256_fmadd_ps(b, gv[v], acc[r][v]);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < RC; ++r) {  // a constant bound: acc stays in registers
    if (r >= valid) break;
#pragma GCC unroll 4
    for (int v = 0; v < CW; ++v) {
      float* o = out + r * co + 8 * v;
      _mm256_storeu_ps(o, _mm256_add_ps(_mm256_loadu_ps(o), acc[r][v]));
    }
  }
}

constexpr int64_t kPack = 64;  // pairs whose rows stay in L1 over the blocks

// The weight gradient of the pairs [lo, hi) of one offset into out (ci x co): kPack pairs at a
// time, RC x CW blocks over their rows, read in place (their input rows copied and padded to a
// multiple of RC with zeros where ci is not one).
template <int CW, int RC>
void segment_grad(const float* feats, int64_t ci, const float* grad, int64_t co,
                  const int32_t* src, const int32_t* dst, int64_t lo, int64_t hi,
                  float* out) {
  const int64_t cip = (ci + RC - 1) / RC * RC;
  const bool padded = cip != ci;
  const bool ahead = ci + co > 16;  // the next pack's rows fetched early (not worth it for 8 x 8)
  std::vector<float> xs(padded ? kPack * cip : 0, 0.0f);
  const float* xp[kPack];
  const float* gp[kPack];
  for (int64_t start = lo; start < hi; start += kPack) {
    const int64_t n = std::min(hi, start + kPack) - start;
    for (int64_t p = start + kPack; ahead && p < std::min(hi, start + 2 * kPack); ++p) {
      prefetch_row(feats + static_cast<int64_t>(src[p]) * ci, ci);  // the next pack's rows
      prefetch_row(grad + static_cast<int64_t>(dst[p]) * co, co);
    }
    for (int64_t p = 0; p < n; ++p) {
      const float* x = feats + static_cast<int64_t>(src[start + p]) * ci;
      if (padded) std::copy_n(x, ci, xs.data() + p * cip);
      xp[p] = padded ? xs.data() + p * cip : x;
      gp[p] = grad + static_cast<int64_t>(dst[start + p]) * co;
    }
    for (int64_t c = 0; c < cip; c += RC)
      for (int64_t col = 0; col < co; col += 8 * CW)
        grad_block<CW, RC>(xp, c, gp, col, co, n, out + c * co + col,
                           std::min<int64_t>(RC, ci - c));
  }
}

void segment_grad_any(const float* feats, int64_t ci, const float* grad, int64_t co,
                      const int32_t* src, const int32_t* dst, int64_t lo, int64_t hi,
                      float* out) {
  for (int64_t p = lo; p < hi; ++p) {
    const float* x = feats + static_cast<int64_t>(src[p]) * ci;
    const float* g = grad + static_cast<int64_t>(dst[p]) * co;
    for (int64_t c = 0; c < ci; ++c)
      for (int64_t j = 0; j < co; ++j) out[c * co + j] += x[c] * g[j];
  }
}

// The blocking for ci x co: CW vectors of co a pass, RC rows of ci (RC * CW + CW + 1 <= 16
// registers), RC chosen to waste few padded rows (under 7% from 64 rows on); 3 x 4 where co
// is a multiple of 24 below 64 input channels (10-15% faster than 2 x 6 there).
SegmentFn grad_for(int64_t ci, int64_t co) {
  if (co % 24 == 0 && ci % 4 == 0 && ci < 64) return segment_grad<3, 4>;
  if (co % 16 == 0 && (ci % 6 == 0 || ci >= 64)) return segment_grad<2, 6>;
  if (co % 24 == 0) return segment_grad<3, 4>;
  if (co % 16 == 0) return segment_grad<2, 4>;
  if (co % 8 == 0) return segment_grad<1, 8>;
  return segment_grad_any;
}

constexpr int64_t kItem = 4096;  // pairs a work item: threads take items, not offsets

at::Tensor neighbour_weight_grad(const at::Tensor& feats, const at::Tensor& grad,
                                 const at::Tensor& src, const at::Tensor& dst,
                                 const at::Tensor& bounds, const at::Tensor& seg_k,
                                 int64_t offsets) {
  TORCH_CHECK(feats.scalar_type() == at::kFloat && grad.scalar_type() == at::kFloat &&
                  feats.dim() == 2 && grad.dim() == 2,
              "neighbour_weight_grad: float32 features (N, Ci) and gradients (M, Co)");
  check_pairs(src, dst, "neighbour_weight_grad");
  const int64_t ci = feats.size(1), co = grad.size(1), segments = seg_k.numel();
  TORCH_CHECK(bounds.numel() == segments + 1, "neighbour_weight_grad: bounds do not match");
  const at::Tensor f = feats.contiguous(), g = grad.contiguous();
  const at::Tensor k = seg_k.to(at::kLong).contiguous(), b = bounds.to(at::kLong).contiguous();
  const int64_t* kp = k.data_ptr<int64_t>();
  const int64_t* bp = b.data_ptr<int64_t>();
  // work items: (segment, first pair), kItem pairs each, whatever the thread count
  std::vector<int64_t> item_segment, item_start;
  for (int64_t s = 0; s < segments; ++s) {
    TORCH_CHECK(kp[s] >= 0 && kp[s] < offsets, "neighbour_weight_grad: an offset out of range");
    for (int64_t p = bp[s]; p < bp[s + 1]; p += kItem) {
      item_segment.push_back(s);
      item_start.push_back(p);
    }
  }
  const int64_t items = static_cast<int64_t>(item_segment.size());
  at::Tensor partial = at::zeros({items, ci, co}, feats.options());
  const float* fp = f.data_ptr<float>();
  const float* gp = g.data_ptr<float>();
  const int32_t* sp = src.data_ptr<int32_t>();
  const int32_t* dp = dst.data_ptr<int32_t>();
  float* pp = partial.data_ptr<float>();
  const SegmentFn fn = grad_for(ci, co);
  at::parallel_for(0, items, 1, [&](int64_t first, int64_t last) {
    for (int64_t i = first; i < last; ++i) {
      const int64_t s = item_segment[i], lo = item_start[i];
      fn(fp, ci, gp, co, sp, dp, lo, std::min(bp[s + 1], lo + kItem), pp + i * ci * co);
    }
  });
  // each offset's items summed in order
  at::Tensor out = at::zeros({offsets, ci, co}, feats.options());
  float* op = out.data_ptr<float>();
  for (int64_t i = 0; i < items; ++i) {
    float* o = op + kp[item_segment[i]] * ci * co;
    const float* q = pp + i * ci * co;
    for (int64_t j = 0; j < ci * co; ++j) o[j] += q[j];
  }
  return out;
}

// Batch norm in training over the rows of x (N, C): per channel the mean and the biased
// variance, y = (x - mean) * invstd * w + b; its backward from dy. The channel sums are
// taken in chunks of kNormRows rows (in float, about the first row to keep the variance's
// sums small), the chunks' partials added in double in order, whatever the thread count.
constexpr int64_t kNormRows = 1024;

// Per chunk of rows, the sums of f(row)[c] for the two functions of `sums`, in order.
template <typename Sums>
std::vector<double> chunk_sums(int64_t n, int64_t c, Sums sums) {
  const int64_t chunks = (n + kNormRows - 1) / kNormRows;
  std::vector<float> partial(chunks * 2 * c, 0.0f);
  at::parallel_for(0, chunks, 1, [&](int64_t first, int64_t last) {
    for (int64_t k = first; k < last; ++k)
      sums(k * kNormRows, std::min(n, (k + 1) * kNormRows), partial.data() + k * 2 * c);
  });
  std::vector<double> total(2 * c, 0.0);
  for (int64_t k = 0; k < chunks; ++k)
    for (int64_t j = 0; j < 2 * c; ++j) total[j] += partial[k * 2 * c + j];
  return total;
}

void check_norm(const at::Tensor& x, const at::Tensor& w, const char* op) {
  TORCH_CHECK(x.scalar_type() == at::kFloat && x.dim() == 2 && x.size(0) > 1 &&
                  w.scalar_type() == at::kFloat && w.numel() == x.size(1),
              op, ": float32 x (N > 1, C) and a weight of C");
}

// (y, mean, invstd, var): var biased, as the running variance is updated from it; y is
// max(y, 0) where relu.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> batch_norm_forward(
    const at::Tensor& input, const at::Tensor& weight, const at::Tensor& bias, double eps,
    bool relu) {
  check_norm(input, weight, "batch_norm_forward");
  const at::Tensor x = input.contiguous();
  const int64_t n = x.size(0), c = x.size(1);
  const float* __restrict__ xp = x.data_ptr<float>();
  const std::vector<double> sums = chunk_sums(n, c, [&](int64_t lo, int64_t hi, float* __restrict__ out) {
    for (int64_t r = lo; r < hi; ++r)
      for (int64_t j = 0; j < c; ++j) {
        const float d = xp[r * c + j] - xp[j];
        out[j] += d;
        out[c + j] += d * d;
      }
  });
  at::Tensor mean = at::empty({c}, x.options()), invstd = at::empty({c}, x.options());
  at::Tensor var = at::empty({c}, x.options());
  std::vector<float> scale(c), shift(c);
  const at::Tensor w = weight.contiguous(), b = bias.contiguous();
  const float* wp = w.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  float* mp = mean.data_ptr<float>();
  float* ip = invstd.data_ptr<float>();
  float* vp = var.data_ptr<float>();
  for (int64_t j = 0; j < c; ++j) {
    const double d = sums[j] / n, v = std::max(sums[c + j] / n - d * d, 0.0);
    const double m = xp[j] + d, inv = 1.0 / std::sqrt(v + eps);
    mp[j] = static_cast<float>(m);
    vp[j] = static_cast<float>(v);
    ip[j] = static_cast<float>(inv);
    scale[j] = static_cast<float>(wp[j] * inv);
    shift[j] = static_cast<float>(bp[j] - m * wp[j] * inv);
  }
  at::Tensor y = at::empty_like(x);
  float* __restrict__ yp = y.data_ptr<float>();
  at::parallel_for(0, n, kNormRows, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r)
      for (int64_t j = 0; j < c; ++j) yp[r * c + j] = xp[r * c + j] * scale[j] + shift[j];
    if (relu)
      for (int64_t i = lo * c; i < hi * c; ++i) yp[i] = std::max(yp[i], 0.0f);
  });
  return {y, mean, invstd, var};
}

// (dx, dw, db) of batch_norm_forward's y; with kRelu, of the y before a fused ReLU whose
// output is rp: the gradient counts where rp > 0 only (read in both passes, no copy made).
template <bool kRelu>
std::tuple<at::Tensor, at::Tensor, at::Tensor> norm_backward(
    const at::Tensor& x, const at::Tensor& dy, const float* __restrict__ rp,
    const at::Tensor& mean, const at::Tensor& invstd, const at::Tensor& weight) {
  const int64_t n = x.size(0), c = x.size(1);
  const float* __restrict__ xp = x.data_ptr<float>();
  const float* __restrict__ gp = dy.data_ptr<float>();
  const auto grad_at = [=](int64_t i) {
    const float g = gp[i];
    if constexpr (kRelu) return rp[i] > 0.0f ? g : 0.0f;
    return g;
  };
  const at::Tensor mc = mean.contiguous();
  const std::vector<float> m(mc.data_ptr<float>(), mc.data_ptr<float>() + c);
  const std::vector<double> sums = chunk_sums(n, c, [&](int64_t lo, int64_t hi, float* __restrict__ out) {
    for (int64_t r = lo; r < hi; ++r)
      for (int64_t j = 0; j < c; ++j) {
        const float g = grad_at(r * c + j);
        out[j] += g;
        out[c + j] += g * (xp[r * c + j] - m[j]);
      }
  });
  at::Tensor db = at::empty({c}, x.options()), dw = at::empty({c}, x.options());
  std::vector<float> a(c), k(c), off(c);  // dx = a * dy + k * (x - mean) + off
  const at::Tensor is = invstd.contiguous(), w = weight.contiguous();
  const float* ip = is.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  float* dbp = db.data_ptr<float>();
  float* dwp = dw.data_ptr<float>();
  for (int64_t j = 0; j < c; ++j) {
    dbp[j] = static_cast<float>(sums[j]);
    dwp[j] = static_cast<float>(sums[c + j] * ip[j]);
    const double g = static_cast<double>(wp[j]) * ip[j];
    a[j] = static_cast<float>(g);
    k[j] = static_cast<float>(-g * ip[j] * ip[j] * sums[c + j] / n);
    off[j] = static_cast<float>(-g * sums[j] / n);
  }
  at::Tensor dx = at::empty_like(x);
  float* __restrict__ dp = dx.data_ptr<float>();
  at::parallel_for(0, n, kNormRows, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r)
      for (int64_t j = 0; j < c; ++j)
        dp[r * c + j] = a[j] * grad_at(r * c + j) + k[j] * (xp[r * c + j] - m[j]) + off[j];
  });
  return {dx, dw, db};
}

// (dx, dw, db) of batch_norm_forward's y; where `relu_out` (a fused ReLU's y) is given, of
// the y before the ReLU.
std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_backward(
    const at::Tensor& grad, const at::Tensor& input, const at::Tensor& mean,
    const at::Tensor& invstd, const at::Tensor& weight,
    const std::optional<at::Tensor>& relu_out) {
  check_norm(input, weight, "batch_norm_backward");
  TORCH_CHECK(grad.sizes() == input.sizes() && grad.scalar_type() == at::kFloat,
              "batch_norm_backward: a float32 gradient the shape of x");
  TORCH_CHECK(!relu_out || (relu_out->sizes() == input.sizes() &&
                            relu_out->scalar_type() == at::kFloat),
              "batch_norm_backward: a float32 ReLU output the shape of x");
  const at::Tensor x = input.contiguous(), dy = grad.contiguous();
  if (!relu_out) return norm_backward<false>(x, dy, nullptr, mean, invstd, weight);
  const at::Tensor kept = relu_out->contiguous();
  return norm_backward<true>(x, dy, kept.data_ptr<float>(), mean, invstd, weight);
}

}  // namespace

TORCH_LIBRARY(pcal, m) {
  m.def("offset_pairs(Tensor keys, Tensor order, Tensor deltas) -> (Tensor, Tensor, Tensor)");
  m.impl("offset_pairs", c10::DispatchKey::CPU, TORCH_FN(offset_pairs));
  m.def("tile_pairs(Tensor src, Tensor dst, Tensor bounds, int rows, int tile) -> "
        "(Tensor, Tensor, Tensor)");
  m.impl("tile_pairs", c10::DispatchKey::CPU, TORCH_FN(tile_pairs));
  m.def("neighbour_sum(Tensor feats, Tensor weight, Tensor src, Tensor dst, Tensor ptr, "
        "Tensor seg_k, int tile, int rows, Tensor? base) -> Tensor");
  m.impl("neighbour_sum", c10::DispatchKey::CPU, TORCH_FN(neighbour_sum));
  m.def("neighbour_weight_grad(Tensor feats, Tensor grad, Tensor src, Tensor dst, "
        "Tensor bounds, Tensor seg_k, int offsets) -> Tensor");
  m.impl("neighbour_weight_grad", c10::DispatchKey::CPU, TORCH_FN(neighbour_weight_grad));
  m.def("batch_norm_forward(Tensor x, Tensor weight, Tensor bias, float eps, bool relu) -> "
        "(Tensor, Tensor, Tensor, Tensor)");
  m.impl("batch_norm_forward", c10::DispatchKey::CPU, TORCH_FN(batch_norm_forward));
  m.def("batch_norm_backward(Tensor grad, Tensor x, Tensor mean, Tensor invstd, "
        "Tensor weight, Tensor? relu_out) -> (Tensor, Tensor, Tensor)");
  m.impl("batch_norm_backward", c10::DispatchKey::CPU, TORCH_FN(batch_norm_backward));
}
