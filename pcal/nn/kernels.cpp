// pcal's compiled sparse-convolution kernel: tiles of destination voxels, each tile's
// accumulators kept in cache while the kernel offsets pass over it.
//
// neighbour_sum(src, weight, table, base):
//   out[d] = base[d] + sum over k with table[k, d] >= 0 of src[table[k, d]] @ weight[k]
// with src (N, Ci), weight (K, Ci, Co), table (K, M) int32 and base (M, Co), float32. The
// forward of a sparse convolution is neighbour_sum over its output voxels' table; the
// gradient of its input is neighbour_sum over its input voxels' table with the transposed
// weights. Rows are summed by one thread each, offsets in order, so the result does not
// depend on the number of threads; threads come from torch's own pool (at::parallel_for),
// so `pcal --threads` counts them. For the usual widths the output channels are a constant
// of the loop (a template), so the compiler keeps a row's sums in vector registers for the
// instruction set the file is built for (AVX2, AVX-512).

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>

namespace {

constexpr int64_t kTile = 32;  // destination rows whose sums stay in cache together

// One tile of rows [begin, end): acc holds their sums (rows x co), in and out.
template <int64_t CO>
void tile_sum(const float* src, int64_t ci, const float* weight, int64_t offsets,
              const int32_t* table, int64_t rows, int64_t begin, int64_t end, float* acc,
              int64_t co_rt) {
  const int64_t co = CO > 0 ? CO : co_rt;
  for (int64_t k = 0; k < offsets; ++k) {
    const float* w = weight + k * ci * co;
    for (int64_t d = begin; d < end; ++d) {
      const int32_t n = table[k * rows + d];
      if (n < 0) continue;
      const float* __restrict__ x = src + static_cast<int64_t>(n) * ci;
      float* __restrict__ a = acc + (d - begin) * co;
      for (int64_t c = 0; c < ci; ++c) {
        const float v = x[c];
        const float* __restrict__ row = w + c * co;
#pragma omp simd
        for (int64_t j = 0; j < co; ++j) a[j] += v * row[j];
      }
    }
  }
}

using TileFn = void (*)(const float*, int64_t, const float*, int64_t, const int32_t*, int64_t,
                        int64_t, int64_t, float*, int64_t);

TileFn tile_for(int64_t co) {
  switch (co) {
    case 8: return tile_sum<8>;
    case 16: return tile_sum<16>;
    case 24: return tile_sum<24>;
    case 32: return tile_sum<32>;
    case 48: return tile_sum<48>;
    case 64: return tile_sum<64>;
    case 96: return tile_sum<96>;
    case 128: return tile_sum<128>;
    case 256: return tile_sum<256>;
    default: return tile_sum<0>;
  }
}

at::Tensor neighbour_sum(const at::Tensor& src, const at::Tensor& weight,
                         const at::Tensor& table, const at::Tensor& base) {
  TORCH_CHECK(src.scalar_type() == at::kFloat && weight.scalar_type() == at::kFloat &&
                  base.scalar_type() == at::kFloat && table.scalar_type() == at::kInt,
              "neighbour_sum: float32 features and weights, an int32 table");
  TORCH_CHECK(src.dim() == 2 && weight.dim() == 3 && base.dim() == 2 && table.dim() == 2,
              "neighbour_sum: src (N, Ci), weight (K, Ci, Co), table (K, M), base (M, Co)");
  const int64_t ci = src.size(1), offsets = weight.size(0), co = weight.size(2);
  const int64_t rows = base.size(0);
  TORCH_CHECK(weight.size(1) == ci && base.size(1) == co && table.size(0) == offsets &&
                  table.size(1) == rows,
              "neighbour_sum: shapes do not match");
  const at::Tensor s = src.contiguous(), w = weight.contiguous(), t = table.contiguous();
  at::Tensor out = base.contiguous().clone();
  const float* sp = s.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  const int32_t* tp = t.data_ptr<int32_t>();
  float* op = out.data_ptr<float>();
  const TileFn tile = tile_for(co);
  at::parallel_for(0, (rows + kTile - 1) / kTile, 1, [&](int64_t first, int64_t last) {
    for (int64_t i = first; i < last; ++i) {
      const int64_t begin = i * kTile, end = std::min(rows, begin + kTile);
      // the tile's sums start as its rows of base, in the output itself (contiguous)
      tile(sp, ci, wp, offsets, tp, rows, begin, end, op + begin * co, co);
    }
  });
  return out;
}

// grad_weight[k] = sum over d with table[k, d] >= 0 of outer(src[table[k, d]], grad[d]):
// each offset summed by one thread, its (Ci, Co) block kept in cache.
template <int64_t CO>
void offset_grad(const float* src, int64_t ci, const float* grad, const int32_t* table,
                 int64_t rows, float* out, int64_t co_rt) {
  const int64_t co = CO > 0 ? CO : co_rt;
  for (int64_t d = 0; d < rows; ++d) {
    const int32_t n = table[d];
    if (n < 0) continue;
    const float* __restrict__ x = src + static_cast<int64_t>(n) * ci;
    const float* __restrict__ g = grad + d * co;
    for (int64_t c = 0; c < ci; ++c) {
      const float v = x[c];
      float* __restrict__ row = out + c * co;
#pragma omp simd
      for (int64_t j = 0; j < co; ++j) row[j] += v * g[j];
    }
  }
}

using GradFn = void (*)(const float*, int64_t, const float*, const int32_t*, int64_t, float*,
                        int64_t);

GradFn grad_for(int64_t co) {
  switch (co) {
    case 8: return offset_grad<8>;
    case 16: return offset_grad<16>;
    case 24: return offset_grad<24>;
    case 32: return offset_grad<32>;
    case 48: return offset_grad<48>;
    case 64: return offset_grad<64>;
    case 96: return offset_grad<96>;
    case 128: return offset_grad<128>;
    case 256: return offset_grad<256>;
    default: return offset_grad<0>;
  }
}

at::Tensor neighbour_weight_grad(const at::Tensor& src, const at::Tensor& grad,
                                 const at::Tensor& table) {
  TORCH_CHECK(src.scalar_type() == at::kFloat && grad.scalar_type() == at::kFloat &&
                  table.scalar_type() == at::kInt,
              "neighbour_weight_grad: float32 features and gradients, an int32 table");
  const int64_t ci = src.size(1), co = grad.size(1), offsets = table.size(0);
  const int64_t rows = grad.size(0);
  TORCH_CHECK(table.size(1) == rows, "neighbour_weight_grad: shapes do not match");
  const at::Tensor s = src.contiguous(), g = grad.contiguous(), t = table.contiguous();
  at::Tensor out = at::zeros({offsets, ci, co}, src.options());
  const float* sp = s.data_ptr<float>();
  const float* gp = g.data_ptr<float>();
  const int32_t* tp = t.data_ptr<int32_t>();
  float* op = out.data_ptr<float>();
  const GradFn fn = grad_for(co);
  at::parallel_for(0, offsets, 1, [&](int64_t first, int64_t last) {
    for (int64_t k = first; k < last; ++k)
      fn(sp, ci, gp, tp + k * rows, rows, op + k * ci * co, co);
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(pcal, m) {
  m.def("neighbour_sum(Tensor src, Tensor weight, Tensor table, Tensor base) -> Tensor");
  m.impl("neighbour_sum", c10::DispatchKey::CPU, TORCH_FN(neighbour_sum));
  m.def("neighbour_weight_grad(Tensor src, Tensor grad, Tensor table) -> Tensor");
  m.impl("neighbour_weight_grad", c10::DispatchKey::CPU, TORCH_FN(neighbour_weight_grad));
}
