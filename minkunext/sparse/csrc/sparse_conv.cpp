// Output-stationary sparse convolution on the CPU: the optional `cpp` backend of minkunext.
//
// gather_gemm: out[r] = bias + sum_k src[table[r, k]] @ w[k] for every row r (table -1: no
//   neighbour). Per block of output rows, for each offset: the rows of the block that have a
//   neighbour are gathered (converted to fp32) into a buffer, multiplied by w[k] into a second
//   buffer and added to the block's fp32 accumulator, which is written once. Blocks are taken
//   from a shared counter by every thread of one parallel region (a thread that loses its core
//   leaves its blocks to the others).
// weight_grad: grad_w[k] = sum over the pairs (i, o) of offset k of src[i]^T grad[o], in chunks
//   of pairs, each thread into its own fp32 partial sums, added at the end.
// The GEMMs are ATen's cpublas::brgemm (oneDNN's JIT kernels where present), or the BLAS sgemm
// that torch links (MKL on x86) where the reduction is long (brgemm does not block it for the
// cache); inputs of at most kDirect channels skip the GEMM for a multiply-add per row.
#include <torch/extension.h>

#include <ATen/Parallel.h>
#include <ATen/native/CPUBlas.h>

#include <algorithm>
#include <atomic>
#include <cstring>
#include <vector>

// The sgemm torch is linked with (MKL / OpenBLAS), found at load time; null where absent.
extern "C" void sgemm_(const char*, const char*, const int*, const int*, const int*, const float*,
                       const float*, const int*, const float*, const int*, const float*, float*,
                       const int*) __attribute__((weak));

namespace {

constexpr int64_t kDirect = 4;        // at most this many input channels: no GEMM

#if defined(__x86_64__) || defined(_M_X64)
inline bool have_sgemm() { return sgemm_ != nullptr; }  // MKL: sequential inside our threads
#else
inline bool have_sgemm() { return false; }
#endif

// Row-major C[m, n] (ld ldc) = (add ? C : 0) + op(A)[m, k] @ B[k, n] (ld ldb); op(A) is A[m, k]
// (ld lda), or with trans_a the transpose of A stored [k, m] (sgemm only). blas: sgemm, which
// is column-major, so it computes C^T = B^T op(A)^T.
inline void block_gemm(int64_t m, int64_t n, int64_t k, const float* A, int64_t lda,
                       const float* B, int64_t ldb, float* C, int64_t ldc, bool add, bool blas,
                       bool trans_a = false) {
  TORCH_CHECK(blas || !trans_a, "block_gemm: a transposed operand needs the BLAS sgemm");
  if (blas) {
    const int mi = static_cast<int>(n), ni = static_cast<int>(m), ki = static_cast<int>(k);
    const int la = static_cast<int>(ldb), lb = static_cast<int>(lda), lc = static_cast<int>(ldc);
    const float one = 1.f, beta = add ? 1.f : 0.f;
    sgemm_("N", trans_a ? "T" : "N", &mi, &ni, &ki, &one, B, &la, A, &lb, &beta, C, &lc);
    return;
  }
  at::native::cpublas::brgemm(m, n, k, lda, ldb, ldc, add, A, B, C);
}

constexpr int64_t kAlign = 16;  // GEMM row counts are padded to this (fewer distinct kernels)

inline int64_t pad_rows(int64_t m) { return (m + kAlign - 1) / kAlign * kAlign; }

// A leading dimension that is not a multiple of 256 bytes: rows 1 KB / 4 KB apart map onto the
// same L1 sets and evict each other inside the GEMM.
inline int64_t padded_ld(int64_t n) { return n % 64 == 0 ? n + 16 : n; }

template <typename T>
inline void load_row(const T* src, float* dst, int64_t n) {
  for (int64_t c = 0; c < n; ++c) dst[c] = static_cast<float>(src[c]);
}

template <>
inline void load_row<float>(const float* src, float* dst, int64_t n) {
  std::memcpy(dst, src, n * sizeof(float));
}

template <typename T>
void gather_gemm_impl(const int32_t* table, const bool* ident, const T* src, const float* w,
                      const float* bias, T* out, int64_t rows, int64_t K, int64_t cin,
                      int64_t cout, int64_t block, int64_t tile, int64_t blas_min_k) {
  const int64_t nblocks = (rows + block - 1) / block, ntiles = (cout + tile - 1) / tile;
  const int64_t nitems = nblocks * ntiles;
  // the weight of each column tile, [K, cin, ldt] contiguous (ldt: tile width, padded)
  const int64_t ldt = padded_ld(tile), lda = padded_ld(cin);
  std::vector<float> wp(ntiles * K * cin * ldt, 0.f);
  at::parallel_for(0, ntiles * K, 1, [&](int64_t s0, int64_t s1) {
    for (int64_t q = s0; q < s1; ++q) {
      const int64_t t = q / K, k = q % K, c0 = t * tile, nt = std::min(tile, cout - c0);
      for (int64_t i = 0; i < cin; ++i)
        std::memcpy(&wp[((t * K + k) * cin + i) * ldt], w + (k * cin + i) * cout + c0,
                    nt * sizeof(float));
    }
  });
  std::atomic<int64_t> next{0};
  const bool long_k = blas_min_k > 0 && cin >= blas_min_k && have_sgemm();
  const int64_t nthreads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), nitems));
  at::parallel_for(0, nthreads, 1, [&](int64_t, int64_t) {
    std::vector<float> acc(block * tile), a(block * lda), prod(block * tile);
    std::vector<int32_t> local(block);
    for (int64_t it = next++; it < nitems; it = next++) {
      const int64_t b = it / ntiles, c0 = (it % ntiles) * tile;
      const int64_t nt = std::min(tile, cout - c0);
      const int64_t s = b * block, e = std::min(rows, s + block), n = e - s;
      for (int64_t j = 0; j < n; ++j) {
        if (bias != nullptr) std::memcpy(&acc[j * nt], bias + c0, nt * sizeof(float));
        else std::fill(&acc[j * nt], &acc[j * nt] + nt, 0.f);
      }
      const float* wt = &wp[(it % ntiles) * K * cin * ldt];  // this tile's [K, cin, ldt]
      if (cin <= kDirect) {  // a multiply-add per neighbour and channel, row by row
        for (int64_t j = 0; j < n; ++j) {
          float* dst = &acc[j * nt];
          const int32_t* tr = table + (s + j) * K;
          for (int64_t k = 0; k < K; ++k) {
            const int32_t r = tr[k];
            if (r < 0) continue;
            for (int64_t c = 0; c < cin; ++c) {
              const float v = static_cast<float>(src[static_cast<int64_t>(r) * cin + c]);
              const float* wr = wt + (k * cin + c) * ldt;
              for (int64_t q = 0; q < nt; ++q) dst[q] += v * wr[q];
            }
          }
        }
      } else for (int64_t k = 0; k < K; ++k) {  // a gathered GEMM per offset
        const float* wk = wt + k * cin * ldt;
        if (ident[k] && std::is_same<T, float>::value) {  // rows s..e onto themselves
          block_gemm(n, nt, cin, reinterpret_cast<const float*>(src) + s * cin, cin, wk, ldt,
                     acc.data(), nt, true, long_k);
          continue;
        }
        int64_t m = 0;
        for (int64_t j = 0; j < n; ++j) {
          const int32_t r = table[(s + j) * K + k];
          if (r < 0) continue;
          load_row(src + static_cast<int64_t>(r) * cin, &a[m * lda], cin);
          local[m++] = static_cast<int32_t>(j);
        }
        if (m == 0) continue;
        if (m == n) {  // every row of the block, in order: accumulate in place
          block_gemm(n, nt, cin, a.data(), lda, wk, ldt, acc.data(), nt, true, long_k);
          continue;
        }
        const int64_t mp = long_k ? m : std::min(pad_rows(m), block);  // brgemm: fewer shapes
        std::fill(a.begin() + m * lda, a.begin() + mp * lda, 0.f);
        block_gemm(mp, nt, cin, a.data(), lda, wk, ldt, prod.data(), nt, false, long_k);
        for (int64_t i = 0; i < m; ++i) {
          float* dst = &acc[local[i] * nt];
          const float* p = &prod[i * nt];
          for (int64_t c = 0; c < nt; ++c) dst[c] += p[c];
        }
      }
      for (int64_t j = 0; j < n; ++j) {
        T* o = out + (s + j) * cout + c0;
        const float* q = &acc[j * nt];
        for (int64_t c = 0; c < nt; ++c) o[c] = static_cast<T>(q[c]);
      }
    }
    at::native::cpublas::brgemm_release(false);
  });
}

// bf16 on a CPU with bf16 matrix units (AMX; ATen's cpublas::could_pack): the weights rounded
// to bf16 and packed (VNNI) in panels of kPanel columns, the gathered rows kept in bf16, each
// panel's products summed in fp32 by brgemm; otherwise as gather_gemm_impl. cin must be even.
constexpr int64_t kPanel = 64;  // the widest packed B of oneDNN's brgemm ukernel

inline bool amx_bf16() { return at::native::cpublas::could_pack(at::kBFloat16); }

// B [k, n] (ld ldb, n <= kPanel) packed for bf16 brgemm into dst [k * kPanel]
inline void pack_panel(int64_t k, int64_t n, const at::BFloat16* B, int64_t ldb,
                       at::BFloat16* dst) {
  at::native::cpublas::pack(k, n, ldb, kPanel, at::kBFloat16, at::kBFloat16, B, dst);
}

// C[m, :n] (ld ldc) = (add ? C : 0) + A[m, k] (ld lda) @ the packed panels of B (n columns)
inline void panel_gemm(int64_t m, int64_t n, int64_t k, const at::BFloat16* A, int64_t lda,
                       const at::BFloat16* packed, float* C, int64_t ldc, bool add) {
  for (int64_t p = 0; p * kPanel < n; ++p) {
    const int64_t np = std::min(kPanel, n - p * kPanel);
    at::native::cpublas::brgemm(m, np, k, lda, kPanel, ldc, add, A, packed + p * k * kPanel,
                                C + p * kPanel, true);
  }
}

void gather_gemm_amx(const int32_t* table, const bool* ident, const at::BFloat16* src,
                     const float* w, const float* bias, at::BFloat16* out, int64_t rows,
                     int64_t K, int64_t cin, int64_t cout, int64_t block, int64_t tile) {
  tile = std::max(kPanel, tile / kPanel * kPanel);
  const int64_t nblocks = (rows + block - 1) / block, ntiles = (cout + tile - 1) / tile;
  const int64_t npanels = (cout + kPanel - 1) / kPanel, nitems = nblocks * ntiles;
  // offset k, panel p: the packed [cin, kPanel] at wp[(k * npanels + p) * cin * kPanel]
  std::vector<at::BFloat16> wp(K * npanels * cin * kPanel);
  at::parallel_for(0, K * npanels, 1, [&](int64_t s0, int64_t s1) {
    std::vector<at::BFloat16> tmp(cin * kPanel);
    for (int64_t q = s0; q < s1; ++q) {
      const int64_t k = q / npanels, c0 = (q % npanels) * kPanel;
      const int64_t nt = std::min(kPanel, cout - c0);
      for (int64_t i = 0; i < cin; ++i)
        for (int64_t c = 0; c < nt; ++c)
          tmp[i * kPanel + c] = static_cast<at::BFloat16>(w[(k * cin + i) * cout + c0 + c]);
      pack_panel(cin, nt, tmp.data(), kPanel, &wp[q * cin * kPanel]);
    }
  });
  std::atomic<int64_t> next{0};
  const int64_t nthreads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), nitems));
  at::parallel_for(0, nthreads, 1, [&](int64_t, int64_t) {
    std::vector<float> acc(block * tile), prod(block * tile);
    std::vector<at::BFloat16> a(block * cin);
    std::vector<int32_t> local(block);
    for (int64_t it = next++; it < nitems; it = next++) {
      const int64_t b = it / ntiles, t = it % ntiles, c0 = t * tile;
      const int64_t nt = std::min(tile, cout - c0), p0 = c0 / kPanel;
      const int64_t s = b * block, e = std::min(rows, s + block), n = e - s;
      for (int64_t j = 0; j < n; ++j) {
        if (bias != nullptr) std::memcpy(&acc[j * nt], bias + c0, nt * sizeof(float));
        else std::fill(&acc[j * nt], &acc[j * nt] + nt, 0.f);
      }
      for (int64_t k = 0; k < K; ++k) {
        const at::BFloat16* wk = &wp[(k * npanels + p0) * cin * kPanel];
        if (ident[k]) {  // rows s..e onto themselves
          panel_gemm(n, nt, cin, src + s * cin, cin, wk, acc.data(), nt, true);
          continue;
        }
        int64_t m = 0;
        for (int64_t j = 0; j < n; ++j) {
          const int32_t r = table[(s + j) * K + k];
          if (r < 0) continue;
          std::memcpy(&a[m * cin], src + static_cast<int64_t>(r) * cin,
                      cin * sizeof(at::BFloat16));
          local[m++] = static_cast<int32_t>(j);
        }
        if (m == 0) continue;
        if (m == n) {  // every row of the block, in order: accumulate in place
          panel_gemm(n, nt, cin, a.data(), cin, wk, acc.data(), nt, true);
          continue;
        }
        const int64_t mp = std::min(pad_rows(m), block);  // fewer distinct shapes
        std::fill(a.begin() + m * cin, a.begin() + mp * cin, at::BFloat16(0.f));
        panel_gemm(mp, nt, cin, a.data(), cin, wk, prod.data(), nt, false);
        for (int64_t i = 0; i < m; ++i) {
          float* dst = &acc[local[i] * nt];
          const float* p = &prod[i * nt];
          for (int64_t c = 0; c < nt; ++c) dst[c] += p[c];
        }
      }
      for (int64_t j = 0; j < n; ++j) {
        at::BFloat16* o = out + (s + j) * cout + c0;
        const float* q = &acc[j * nt];
        for (int64_t c = 0; c < nt; ++c) o[c] = static_cast<at::BFloat16>(q[c]);
      }
    }
    at::native::cpublas::brgemm_release(true);
  });
}

// The weight gradient's work items: (offset, first pair) of each run of at most `chunk` pairs
// of every offset's pairs bounds[k] .. bounds[k + 1].
inline std::vector<std::pair<int64_t, int64_t>> pair_chunks(const int64_t* bounds, int64_t K,
                                                            int64_t chunk) {
  std::vector<std::pair<int64_t, int64_t>> items;
  for (int64_t k = 0; k < K; ++k)
    for (int64_t p = bounds[k]; p < bounds[k + 1]; p += chunk) items.emplace_back(k, p);
  return items;
}

// gw [rows, cout] = the sum of the first `used` per-thread partial sums (each [rows, ldg])
inline void sum_partials(const std::vector<std::vector<float>>& partial, int64_t used,
                         int64_t rows, int64_t cout, int64_t ldg, float* gw) {
  at::parallel_for(0, rows, 64, [&](int64_t s, int64_t e) {
    for (int64_t r = s; r < e; ++r)
      for (int64_t c = 0; c < cout; ++c) {
        float v = 0.f;
        for (int64_t t = 0; t < used; ++t) v += partial[t][r * ldg + c];
        gw[r * cout + c] = v;
      }
  });
}

// grad_w[k] += X^T G over the pairs of offset k, bf16 on AMX: X^T [cin, m] gathered transposed,
// G [m, cout] gathered and packed a chunk at a time; per-thread fp32 sums.
void weight_grad_amx(const int64_t* in_idx, const int64_t* out_idx, const int64_t* bounds,
                     const at::BFloat16* src, const at::BFloat16* grad, float* gw, int64_t K,
                     int64_t cin, int64_t cout, int64_t chunk) {
  const auto items = pair_chunks(bounds, K, chunk);
  const int64_t nitems = static_cast<int64_t>(items.size());
  if (nitems == 0) return;
  const int64_t nthreads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), nitems));
  const int64_t npanels = (cout + kPanel - 1) / kPanel, ldg = padded_ld(cout);
  std::vector<std::vector<float>> partial(nthreads);
  std::atomic<int64_t> next{0}, slot{0};
  at::parallel_for(0, nthreads, 1, [&](int64_t, int64_t) {
    const int64_t me = slot++;
    std::vector<float>& part = partial[me];
    part.assign(K * cin * ldg, 0.f);
    const int64_t cp = pad_rows(chunk), ldx = padded_ld(cp);
    std::vector<at::BFloat16> xt(cin * ldx), g(cp * cout), gp(npanels * cp * kPanel);
    for (int64_t it = next++; it < nitems; it = next++) {
      const int64_t k = items[it].first, p0 = items[it].second;
      const int64_t m = std::min(chunk, bounds[k + 1] - p0), mp = pad_rows(m);
      for (int64_t j = 0; j < m; ++j) {
        const at::BFloat16* xr = src + in_idx[p0 + j] * cin;
        for (int64_t c = 0; c < cin; ++c) xt[c * ldx + j] = xr[c];
        std::memcpy(&g[j * cout], grad + out_idx[p0 + j] * cout, cout * sizeof(at::BFloat16));
      }
      for (int64_t c = 0; c < cin; ++c)
        std::fill(&xt[c * ldx + m], &xt[c * ldx + mp], at::BFloat16(0.f));
      std::fill(g.begin() + m * cout, g.begin() + mp * cout, at::BFloat16(0.f));
      for (int64_t p = 0; p < npanels; ++p)
        pack_panel(mp, std::min(kPanel, cout - p * kPanel), &g[p * kPanel], cout,
                   &gp[p * mp * kPanel]);
      float* pk = &part[k * cin * ldg];
      for (int64_t p = 0; p < npanels; ++p)
        at::native::cpublas::brgemm(cin, std::min(kPanel, cout - p * kPanel), mp, ldx, kPanel,
                                    ldg, true, xt.data(), &gp[p * mp * kPanel], pk + p * kPanel,
                                    true);
    }
    at::native::cpublas::brgemm_release(true);
  });
  sum_partials(partial, slot.load(), K * cin, cout, ldg, gw);
}

template <typename T>
void weight_grad_impl(const int64_t* in_idx, const int64_t* out_idx, const int64_t* bounds,
                      const T* src, const T* grad, float* gw, int64_t K, int64_t cin,
                      int64_t cout, int64_t chunk, bool blas) {
  const auto items = pair_chunks(bounds, K, chunk);
  const int64_t nitems = static_cast<int64_t>(items.size());
  if (nitems == 0) return;
  const int64_t nthreads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), nitems));
  std::vector<std::vector<float>> partial(nthreads);
  const int64_t ldg = padded_ld(cout);
  const bool use_sgemm = blas && have_sgemm() && cin > kDirect;
  std::atomic<int64_t> next{0}, slot{0};
  at::parallel_for(0, nthreads, 1, [&](int64_t, int64_t) {
    const int64_t me = slot++;
    std::vector<float>& part = partial[me];
    part.assign(K * cin * ldg, 0.f);
    std::vector<float> xt(use_sgemm ? 0 : cin * (chunk + 16)), g(chunk * ldg), row(cin);
    std::vector<float> xr(use_sgemm ? chunk * cin : 0);
    for (int64_t it = next++; it < nitems; it = next++) {
      const int64_t k = items[it].first, p0 = items[it].second;
      const int64_t m = std::min(chunk, bounds[k + 1] - p0), mp = pad_rows(m), ldx = padded_ld(mp);
      float* pk = &part[k * cin * ldg];
      if (cin <= kDirect) {  // a multiply-add per pair and channel
        for (int64_t j = 0; j < m; ++j) {
          load_row(grad + out_idx[p0 + j] * cout, g.data(), cout);
          for (int64_t c = 0; c < cin; ++c) {
            const float v = static_cast<float>(src[in_idx[p0 + j] * cin + c]);
            float* dst = pk + c * ldg;
            for (int64_t q = 0; q < cout; ++q) dst[q] += v * g[q];
          }
        }
        continue;
      }
      if (use_sgemm) {  // part[cin, cout] += X^T G, X read transposed in place (no copy)
        for (int64_t j = 0; j < m; ++j) {
          load_row(src + in_idx[p0 + j] * cin, &xr[j * cin], cin);
          load_row(grad + out_idx[p0 + j] * cout, &g[j * ldg], cout);
        }
        block_gemm(cin, cout, m, xr.data(), cin, g.data(), ldg, pk, ldg, true, true, true);
        continue;
      }
      for (int64_t j = 0; j < m; ++j) {
        load_row(src + in_idx[p0 + j] * cin, row.data(), cin);
        for (int64_t c = 0; c < cin; ++c) xt[c * ldx + j] = row[c];
        load_row(grad + out_idx[p0 + j] * cout, &g[j * ldg], cout);
      }
      for (int64_t c = 0; c < cin; ++c) std::fill(&xt[c * ldx + m], &xt[c * ldx + mp], 0.f);
      std::fill(g.begin() + m * ldg, g.begin() + mp * ldg, 0.f);
      at::native::cpublas::brgemm(cin, cout, mp, ldx, ldg, ldg, true, xt.data(), g.data(), pk);
    }
    at::native::cpublas::brgemm_release(false);
  });
  sum_partials(partial, slot.load(), K * cin, cout, ldg, gw);
}

}  // namespace

// Whether a call with bf16 rows of cin channels takes the AMX path (asked, and possible here).
inline bool amx_path(bool use_amx, const torch::Tensor& src, int64_t cin) {
  return use_amx && src.scalar_type() == at::kBFloat16 && cin > kDirect && cin % 2 == 0 &&
         amx_bf16();
}

// out [rows, cout] in src's dtype; w fp32 [K, cin, cout]; bias fp32 [cout] or empty.
torch::Tensor gather_gemm(torch::Tensor table, torch::Tensor ident, torch::Tensor src,
                          torch::Tensor w, torch::Tensor bias, int64_t block,
                          int64_t tile, int64_t blas_min_k, bool use_amx) {
  TORCH_CHECK(table.dtype() == torch::kInt32 && table.is_contiguous() && table.dim() == 2,
              "table: contiguous int32 [rows, K]");
  TORCH_CHECK(w.dtype() == torch::kFloat32 && w.is_contiguous() && w.dim() == 3, "w: fp32 [K, cin, cout]");
  TORCH_CHECK(src.is_contiguous() && src.dim() == 2 && src.size(1) == w.size(1), "src: [n, cin]");
  TORCH_CHECK(ident.dtype() == torch::kBool && ident.numel() == w.size(0), "ident: bool [K]");
  const int64_t rows = table.size(0), K = table.size(1), cin = w.size(1), cout = w.size(2);
  TORCH_CHECK(K == w.size(0), "table and w: different K");
  TORCH_CHECK(src.scalar_type() == at::kFloat || src.scalar_type() == at::kBFloat16 ||
              src.scalar_type() == at::kHalf, "src: fp32, bf16 or fp16");
  auto out = torch::empty({rows, cout}, src.options());
  const float* b = bias.numel() ? bias.data_ptr<float>() : nullptr;
  if (rows == 0) return out;
  if (amx_path(use_amx, src, cin)) {
    gather_gemm_amx(table.data_ptr<int32_t>(), ident.data_ptr<bool>(),
                    src.data_ptr<at::BFloat16>(), w.data_ptr<float>(), b,
                    out.data_ptr<at::BFloat16>(), rows, K, cin, cout, block, tile);
    return out;
  }
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, src.scalar_type(), "gather_gemm", [&] {
    gather_gemm_impl<scalar_t>(table.data_ptr<int32_t>(), ident.data_ptr<bool>(),
                               src.data_ptr<scalar_t>(), w.data_ptr<float>(), b,
                               out.data_ptr<scalar_t>(), rows, K, cin, cout, block,
                               std::min(tile, cout), blas_min_k);
  });
  return out;
}

// fp32 [K, cin, cout]; pairs grouped by offset (bounds [K + 1]).
torch::Tensor weight_grad(torch::Tensor in_idx, torch::Tensor out_idx, torch::Tensor bounds,
                          torch::Tensor src, torch::Tensor grad, int64_t chunk, bool blas,
                          bool use_amx) {
  TORCH_CHECK(in_idx.dtype() == torch::kInt64 && out_idx.dtype() == torch::kInt64 &&
              bounds.dtype() == torch::kInt64, "indices: int64");
  TORCH_CHECK(src.is_contiguous() && grad.is_contiguous() && src.scalar_type() == grad.scalar_type(),
              "src, grad: contiguous, one dtype");
  TORCH_CHECK(src.scalar_type() == at::kFloat || src.scalar_type() == at::kBFloat16 ||
              src.scalar_type() == at::kHalf, "src: fp32, bf16 or fp16");
  const int64_t K = bounds.numel() - 1, cin = src.size(1), cout = grad.size(1);
  auto gw = torch::zeros({K, cin, cout}, src.options().dtype(torch::kFloat32));
  if (amx_path(use_amx, src, cin)) {
    weight_grad_amx(in_idx.data_ptr<int64_t>(), out_idx.data_ptr<int64_t>(),
                    bounds.data_ptr<int64_t>(), src.data_ptr<at::BFloat16>(),
                    grad.data_ptr<at::BFloat16>(), gw.data_ptr<float>(), K, cin, cout, chunk);
    return gw;
  }
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, src.scalar_type(), "weight_grad", [&] {
    weight_grad_impl<scalar_t>(in_idx.data_ptr<int64_t>(), out_idx.data_ptr<int64_t>(),
                               bounds.data_ptr<int64_t>(), src.data_ptr<scalar_t>(),
                               grad.data_ptr<scalar_t>(), gw.data_ptr<float>(), K, cin, cout,
                               chunk, blas);
  });
  return gw;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("gather_gemm", &gather_gemm, "output-stationary gather-GEMM (forward / input gradient)");
  m.def("weight_grad", &weight_grad, "weight gradient of a sparse convolution");
  m.def("amx_bf16", &amx_bf16, "whether bf16 runs on the CPU's matrix units (packed brgemm)");
}
