// Multi-scale deformable attention on the CPU: forward and backward, OpenMP through at::parallel_for.
//
// Same arithmetic as the plain-PyTorch reference (bevcar/network/deform_attn.py): bilinear
// sampling with zero padding and align_corners=False, pixel = loc * size - 0.5, weighted by the
// attention weights and summed over levels and points. Layouts (all contiguous):
//   value     (N, M, S, D)   head-major: S = sum of H_l * W_l, levels flattened row-major and
//                            concatenated. One head's maps (S * D values, ~2.5 MB for the
//                            448 x 896 configs) stay in L2 while all its queries sample them;
//                            the (N, S, M, D) layout made every corner read a cache miss.
//   shapes    (L, 2) int64   (H_l, W_l);  starts (L,) int64 offset of each level in S
//   loc       (N, Q, M, L, P, 2) normalised (x, y);  attn (N, Q, M, L, P)
//   out       (N, Q, M, D)
// Work is split over (n, m) pairs (the forward also over blocks of queries). In the backward
// each pair owns the slab grad_value[n, m], so its scatter needs no atomics and the result does
// not depend on the thread count.

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <cstdint>

namespace {

// Bilinear corner weights and addresses of one sampling point; valid[k] is false outside the map.
template <typename scalar_t>
struct Corners {
  scalar_t w[4];
  int64_t off[4];  // element offsets (position * row_stride) from the level's first row
  bool valid[4];
  scalar_t lx, ly;
};

// Returns false when the point reads only zero padding (or is not finite).
template <typename scalar_t>
inline bool corners(scalar_t loc_x, scalar_t loc_y, int64_t H, int64_t W, int64_t row_stride,
                    Corners<scalar_t>& c) {
  const scalar_t x = loc_x * static_cast<scalar_t>(W) - scalar_t(0.5);
  const scalar_t y = loc_y * static_cast<scalar_t>(H) - scalar_t(0.5);
  if (!(x > scalar_t(-1) && y > scalar_t(-1) && x < static_cast<scalar_t>(W) && y < static_cast<scalar_t>(H))) {
    return false;
  }
  const scalar_t fx = std::floor(x), fy = std::floor(y);
  const int64_t x0 = static_cast<int64_t>(fx), y0 = static_cast<int64_t>(fy);
  const int64_t x1 = x0 + 1, y1 = y0 + 1;
  c.lx = x - fx;
  c.ly = y - fy;
  const scalar_t hx = scalar_t(1) - c.lx, hy = scalar_t(1) - c.ly;
  c.w[0] = hy * hx;
  c.w[1] = hy * c.lx;
  c.w[2] = c.ly * hx;
  c.w[3] = c.ly * c.lx;
  const bool vx0 = x0 >= 0, vx1 = x1 < W, vy0 = y0 >= 0, vy1 = y1 < H;
  c.valid[0] = vy0 && vx0;
  c.valid[1] = vy0 && vx1;
  c.valid[2] = vy1 && vx0;
  c.valid[3] = vy1 && vx1;
  c.off[0] = (y0 * W + x0) * row_stride;
  c.off[1] = (y0 * W + x1) * row_stride;
  c.off[2] = (y1 * W + x0) * row_stride;
  c.off[3] = (y1 * W + x1) * row_stride;
  return true;
}

void check_inputs(const torch::Tensor& value, const torch::Tensor& shapes, const torch::Tensor& starts,
                  const torch::Tensor& loc, const torch::Tensor& attn) {
  TORCH_CHECK(value.device().is_cpu() && loc.device().is_cpu() && attn.device().is_cpu(),
              "msda CPU kernel: tensors must be on the CPU");
  TORCH_CHECK(value.dim() == 4 && loc.dim() == 6 && attn.dim() == 5, "msda: bad ranks");
  TORCH_CHECK(value.is_contiguous() && loc.is_contiguous() && attn.is_contiguous(), "msda: inputs must be contiguous");
  TORCH_CHECK(loc.scalar_type() == value.scalar_type() && attn.scalar_type() == value.scalar_type(),
              "msda: value, locations and weights must share a dtype");
  TORCH_CHECK(shapes.scalar_type() == torch::kInt64 && starts.scalar_type() == torch::kInt64, "msda: int64 shapes");
  TORCH_CHECK(loc.size(0) == value.size(0) && loc.size(2) == value.size(1) && loc.size(5) == 2, "msda: shape mismatch");
  TORCH_CHECK(shapes.size(0) == loc.size(3) && starts.size(0) == loc.size(3), "msda: level count mismatch");
}

}  // namespace

// One (n, q, m) output row: sum over levels and points of the weighted corner reads. kD > 0
// fixes the head width at compile time and accumulates in a local buffer (no aliasing with the
// value reads, one store at the end); kD == 0 accumulates in the output row for any width D.
// Measured on one core (benchmarks/msda_core.py --threads 1 --clock cpu): D = 8 (tiny) 0.063 ->
// 0.047 s with the fixed width, but D = 16 (448 x 896 configs) 1.07 -> 1.26 s, so only D = 8
// takes the fixed-width path.
template <typename scalar_t, int kD>
inline void sample_row(const scalar_t* vh, const int64_t* hw, const int64_t* st, const scalar_t* lc,
                       const scalar_t* aw, int64_t L, int64_t P, int64_t D, scalar_t* __restrict__ op) {
  constexpr int kMax = kD > 0 ? kD : 1;
  scalar_t local[kMax];
  const int64_t dd = kD > 0 ? kD : D;
  scalar_t* acc = kD > 0 ? local : op;
  for (int64_t d = 0; d < dd; ++d) acc[d] = 0;
  Corners<scalar_t> c;
  for (int64_t l = 0; l < L; ++l) {
    const int64_t H = hw[2 * l], W = hw[2 * l + 1];
    const scalar_t* vl = vh + st[l] * dd;
    for (int64_t p = 0; p < P; ++p) {
      const int64_t i = l * P + p;
      if (!corners(lc[2 * i], lc[2 * i + 1], H, W, dd, c)) continue;
      const scalar_t a = aw[i];
      for (int k = 0; k < 4; ++k) {
        if (!c.valid[k]) continue;
        const scalar_t wk = a * c.w[k];
        const scalar_t* vp = vl + c.off[k];
        for (int64_t d = 0; d < dd; ++d) acc[d] += wk * vp[d];
      }
    }
  }
  if (acc != op) {
    for (int64_t d = 0; d < dd; ++d) op[d] = acc[d];
  }
}

torch::Tensor msda_forward(const torch::Tensor& value, const torch::Tensor& shapes, const torch::Tensor& starts,
                           const torch::Tensor& loc, const torch::Tensor& attn) {
  check_inputs(value, shapes, starts, loc, attn);
  const int64_t N = value.size(0), M = value.size(1), S = value.size(2), D = value.size(3);
  const int64_t Q = loc.size(1), L = loc.size(3), P = loc.size(4);
  auto out = torch::empty({N, Q, M, D}, value.options());
  const int64_t* hw = shapes.data_ptr<int64_t>();
  const int64_t* st = starts.data_ptr<int64_t>();
  constexpr int64_t kQueryBlock = 512;
  const int64_t n_qb = (Q + kQueryBlock - 1) / kQueryBlock;
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "msda_forward", [&] {
    const scalar_t* v = value.data_ptr<scalar_t>();
    const scalar_t* lc = loc.data_ptr<scalar_t>();
    const scalar_t* aw = attn.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    auto row = D == 8 ? &sample_row<scalar_t, 8> : &sample_row<scalar_t, 0>;
    // Consecutive chunks share a head, so the threads of one step read the same slab.
    at::parallel_for(0, N * M * n_qb, 1, [&](int64_t begin, int64_t end) {
      for (int64_t chunk = begin; chunk < end; ++chunk) {
        const int64_t nm = chunk / n_qb, qb = chunk % n_qb;
        const int64_t n = nm / M, m = nm % M;
        const scalar_t* vh = v + nm * S * D;
        const int64_t q_end = std::min(Q, (qb + 1) * kQueryBlock);
        for (int64_t q = qb * kQueryBlock; q < q_end; ++q) {
          const int64_t nqm = (n * Q + q) * M + m;
          row(vh, hw, st, lc + nqm * L * P * 2, aw + nqm * L * P, L, P, D, o + nqm * D);
        }
      }
    });
  });
  return out;
}

std::vector<torch::Tensor> msda_backward(const torch::Tensor& value, const torch::Tensor& shapes,
                                         const torch::Tensor& starts, const torch::Tensor& loc,
                                         const torch::Tensor& attn, const torch::Tensor& grad_out_in) {
  check_inputs(value, shapes, starts, loc, attn);
  const auto grad_out = grad_out_in.contiguous();
  const int64_t N = value.size(0), M = value.size(1), S = value.size(2), D = value.size(3);
  const int64_t Q = loc.size(1), L = loc.size(3), P = loc.size(4);
  TORCH_CHECK(grad_out.numel() == N * Q * M * D, "msda: grad_out has the wrong size");
  auto grad_value = torch::zeros_like(value);
  auto grad_loc = torch::zeros_like(loc);
  auto grad_attn = torch::zeros_like(attn);
  const int64_t* hw = shapes.data_ptr<int64_t>();
  const int64_t* st = starts.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "msda_backward", [&] {
    const scalar_t* v = value.data_ptr<scalar_t>();
    const scalar_t* lc = loc.data_ptr<scalar_t>();
    const scalar_t* aw = attn.data_ptr<scalar_t>();
    const scalar_t* go = grad_out.data_ptr<scalar_t>();
    scalar_t* gv = grad_value.data_ptr<scalar_t>();
    scalar_t* gl = grad_loc.data_ptr<scalar_t>();
    scalar_t* ga = grad_attn.data_ptr<scalar_t>();
    at::parallel_for(0, N * M, 1, [&](int64_t begin, int64_t end) {
      Corners<scalar_t> c;
      for (int64_t nm = begin; nm < end; ++nm) {
        const int64_t n = nm / M, m = nm % M;
        for (int64_t q = 0; q < Q; ++q) {
          const int64_t nqm = (n * Q + q) * M + m;
          const scalar_t* g = go + nqm * D;
          for (int64_t l = 0; l < L; ++l) {
            const int64_t H = hw[2 * l], W = hw[2 * l + 1];
            const int64_t lvl = (nm * S + st[l]) * D;
            for (int64_t p = 0; p < P; ++p) {
              const int64_t i = (nqm * L + l) * P + p;
              if (!corners(lc[2 * i], lc[2 * i + 1], H, W, D, c)) continue;
              const scalar_t a = aw[i];
              scalar_t dot[4] = {0, 0, 0, 0};
              for (int k = 0; k < 4; ++k) {
                if (!c.valid[k]) continue;
                const scalar_t* vp = v + lvl + c.off[k];
                scalar_t* gvp = gv + lvl + c.off[k];
                const scalar_t wk = a * c.w[k];
                scalar_t s = 0;
                for (int64_t d = 0; d < D; ++d) {
                  s += g[d] * vp[d];
                  gvp[d] += wk * g[d];
                }
                dot[k] = s;
              }
              const scalar_t hx = scalar_t(1) - c.lx, hy = scalar_t(1) - c.ly;
              ga[i] = c.w[0] * dot[0] + c.w[1] * dot[1] + c.w[2] * dot[2] + c.w[3] * dot[3];
              // d w / d x and d y of the four corners (00, 01, 10, 11), chained through pixel = loc * size.
              const scalar_t gx = hy * (dot[1] - dot[0]) + c.ly * (dot[3] - dot[2]);
              const scalar_t gy = hx * (dot[2] - dot[0]) + c.lx * (dot[3] - dot[1]);
              gl[2 * i] = a * gx * static_cast<scalar_t>(W);
              gl[2 * i + 1] = a * gy * static_cast<scalar_t>(H);
            }
          }
        }
      }
    });
  });
  return {grad_value, grad_loc, grad_attn};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &msda_forward, "multi-scale deformable attention forward (CPU)");
  m.def("backward", &msda_backward, "multi-scale deformable attention backward (CPU)");
}
