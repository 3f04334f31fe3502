//! AMX-BF16 matmul for bf16 models: `y = x · Wᵀ` with `x` (M, K) and `W` (N, K) in bf16, as
//! `nn.Linear` stores it, products accumulated in f32 by the tile unit, `y` rounded to bf16.
//!
//! Why: on CPUs with Intel AMX (Sapphire Rapids and later) one `tdpbf16ps` multiplies a 16x32
//! by a 32x16 bf16 tile; a single thread measured ~1.5 TFLOP/s here against ~60 GFLOP/s for
//! f32 FMAs, so a bf16 pass stops being compute-bound (prefill) and its small-row passes read
//! the weights at memory speed. The products of bf16 pairs are exact in f32, so the result
//! equals the f32-widened dot product up to summation order.
//!
//! Layout: the tile unit computes `C (16 x 16) += A (16 x 32) · B (32 x 16)` with B in pairs
//! ("VNNI": row p holds k = 2p, 2p+1 of every column). Taking A from W's rows directly (16 rows
//! at stride K) and B from `x` packed once per call, C is a 16 (n) x 16 (m) block of `yᵀ`.
//! Eight tile registers: four C blocks (2 n-blocks x 2 m-blocks), two A, two B.

use crate::kernels::epilogue::Epilogue;
use half::bf16;
use rayon::prelude::*;
use std::sync::OnceLock;

/// bf16 elements per tile row (64 bytes) = the K step; tiles have 16 rows.
const KT: usize = 32;
const T: usize = 16;

/// Whether the AMX path runs: the CPU has AMX-TILE and AMX-BF16, the kernel granted this
/// process the tile state, and it is not switched off.
pub fn available() -> bool {
    static DETECTED: OnceLock<bool> = OnceLock::new();
    crate::kernels::switch::current().amx && *DETECTED.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    // CPUID.(EAX=7, ECX=0):EDX bit 22 = AMX-BF16, bit 24 = AMX-TILE.
    let leaf7 = std::arch::x86_64::__cpuid_count(7, 0);
    if (leaf7.edx >> 22) & 1 == 0 || (leaf7.edx >> 24) & 1 == 0 {
        return false;
    }
    // Linux hands out the 8 KiB tile data state only on request, once per process:
    // arch_prctl(ARCH_REQ_XCOMP_PERM = 0x1023, XFEATURE_XTILEDATA = 18); without it the first
    // tile instruction faults.
    let ret: i64;
    // SAFETY: a plain syscall with scalar arguments; rcx and r11 are clobbered by `syscall`.
    unsafe {
        std::arch::asm!("syscall", inlateout("rax") 158i64 => ret, in("rdi") 0x1023i64, in("rsi") 18i64, lateout("rcx") _, lateout("r11") _, options(nostack));
    }
    ret == 0
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// Whether `matmul_t` takes these sizes (K in whole tile rows).
pub fn supports(k: usize) -> bool {
    k.is_multiple_of(KT) && k > 0
}

/// `y (m, n) = epi(x (m, k) · w (n, k)ᵀ)` rounded to bf16 (f32 accumulation and epilogue).
/// Needs `available()` and `supports(k)`; rows of `w` past the last multiple of 16 go through
/// `tail` (their `(m, rows)` outputs, epilogue applied).
pub fn matmul_t(
    x: &[bf16],
    w: &[bf16],
    m: usize,
    k: usize,
    n: usize,
    epi: &Epilogue,
    tail: impl Fn(&[bf16], &Epilogue) -> Vec<f32>,
) -> Vec<bf16> {
    assert!(available() && supports(k), "amx::matmul_t called where it does not apply");
    assert_eq!(x.len(), m * k, "x is not (m, k)");
    assert_eq!(w.len(), n * k, "w is not (n, k)");
    let packed = pack_x(x, m, k);
    let mut y = vec![bf16::ZERO; m * n];
    let n_tiles = n - n % T;
    let out = OutPtr(y.as_mut_ptr());
    // Tasks own whole 32-row blocks of W (their columns of y), several per thread for balance.
    let threads = rayon::current_num_threads().max(1);
    let rows_per_task = n_tiles.div_ceil(threads * 4).next_multiple_of(2 * T).max(2 * T);
    (0..n_tiles.div_ceil(rows_per_task)).into_par_iter().for_each(|t| {
        let (n0, n1) = (t * rows_per_task, ((t + 1) * rows_per_task).min(n_tiles));
        // SAFETY: `available()` holds (asserted), every tile access stays inside `w`, `packed`
        // and the task's own columns n0..n1 of `y` (see `rows`).
        unsafe { rows(&packed, m, k, w, n, n0, n1, out, epi) };
    });
    if n_tiles < n {
        // The tail's own epilogue sees its columns from 0: shift the bias to them.
        let shifted = Epilogue { bias: epi.bias.map(|b| &b[n_tiles..]), ..*epi };
        let rest = tail(&w[n_tiles * k..], &shifted);
        for i in 0..m {
            for (j, v) in rest[i * (n - n_tiles)..(i + 1) * (n - n_tiles)].iter().enumerate() {
                y[i * n + n_tiles + j] = bf16::from_f32(*v);
            }
        }
    }
    y
}

/// `x` as B tiles: per 16-row block of x and 32-column step of K, 16 rows (k pairs) of 16 x 2
/// bf16, contiguous (1 KiB a tile); rows past m are zeros.
fn pack_x(x: &[bf16], m: usize, k: usize) -> Vec<bf16> {
    let (mblocks, ksteps) = (m.div_ceil(T), k / KT);
    let mut p = vec![bf16::ZERO; mblocks * ksteps * T * KT];
    for (mb, block) in p.chunks_exact_mut(ksteps * T * KT).enumerate() {
        for row in 0..T.min(m - mb * T) {
            let xr = &x[(mb * T + row) * k..(mb * T + row + 1) * k];
            for (ks, tile) in block.chunks_exact_mut(T * KT).enumerate() {
                for pair in 0..T {
                    tile[pair * KT + row * 2] = xr[ks * KT + 2 * pair];
                    tile[pair * KT + row * 2 + 1] = xr[ks * KT + 2 * pair + 1];
                }
            }
        }
    }
    p
}

#[derive(Clone, Copy)]
struct OutPtr(*mut bf16);
// SAFETY: tasks write disjoint columns of y (their own rows of W).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// Tile configuration (palette 1): every tile 16 rows of 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

/// Configures this thread's eight tiles as 16 rows of 64 bytes (16 f32 or 32 bf16 a row), the
/// shape every kernel here uses; `tilerelease` when done.
///
/// # Safety
/// `available()` must hold.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn configure_tiles() {
    let mut cfg = TileConfig { palette: 1, start_row: 0, reserved: [0; 14], colsb: [0; 16], rows: [0; 16] };
    for t in 0..8 {
        cfg.colsb[t] = 64;
        cfg.rows[t] = T as u8;
    }
    std::arch::asm!("ldtilecfg [{0}]", in(reg) &cfg as *const TileConfig, options(nostack, readonly));
}

/// Rows n0..n1 (multiples of 16) of W against every 16-row block of x, into y's columns.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn rows(packed: &[bf16], m: usize, k: usize, w: &[bf16], n: usize, n0: usize, n1: usize, out: OutPtr, epi: &Epilogue) {
    use std::arch::asm;
    configure_tiles();
    let (mblocks, ksteps) = (m.div_ceil(T), k / KT);
    let w_stride = k * 2; // bytes between rows of W
    let mut c = [[0f32; T * T]; 4];
    let mut nb = n0;
    while nb < n1 {
        let two_n = nb + 2 * T <= n1;
        let mut mb = 0;
        while mb < mblocks {
            let two_m = mb + 1 < mblocks;
            asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
            for ks in 0..ksteps {
                let a0 = w.as_ptr().add(nb * k + ks * KT);
                let a1 = w.as_ptr().add((nb + T).min(n1 - T) * k + ks * KT);
                let b0 = packed.as_ptr().add((mb * ksteps + ks) * T * KT);
                let b1 = packed.as_ptr().add(((mb + 1).min(mblocks - 1) * ksteps + ks) * T * KT);
                // tmm4/5: W rows nb.., nb+16..; tmm6/7: x blocks mb, mb+1; C[n-block][m-block]
                // in tmm0 (0,0), tmm1 (0,1), tmm2 (1,0), tmm3 (1,1). Unused halves are skipped.
                asm!("tileloadd tmm4, [{a} + {s}*1]", "tileloadd tmm6, [{b} + {bs}*1]", "tdpbf16ps tmm0, tmm4, tmm6",
                     a = in(reg) a0, s = in(reg) w_stride, b = in(reg) b0, bs = in(reg) 64usize, options(nostack, readonly));
                if two_m {
                    asm!("tileloadd tmm7, [{b} + {bs}*1]", "tdpbf16ps tmm1, tmm4, tmm7", b = in(reg) b1, bs = in(reg) 64usize, options(nostack, readonly));
                }
                if two_n {
                    asm!("tileloadd tmm5, [{a} + {s}*1]", "tdpbf16ps tmm2, tmm5, tmm6", a = in(reg) a1, s = in(reg) w_stride, options(nostack, readonly));
                    if two_m {
                        asm!("tdpbf16ps tmm3, tmm5, tmm7", options(nostack, nomem));
                    }
                }
            }
            asm!("tilestored [{p} + {s}*1], tmm0", "tilestored [{q} + {s}*1], tmm1", "tilestored [{r} + {s}*1], tmm2", "tilestored [{u} + {s}*1], tmm3",
                 p = in(reg) c[0].as_mut_ptr(), q = in(reg) c[1].as_mut_ptr(), r = in(reg) c[2].as_mut_ptr(), u = in(reg) c[3].as_mut_ptr(), s = in(reg) 64usize, options(nostack));
            for (idx, block) in c.iter().enumerate() {
                let (dn, dm) = (idx / 2, idx % 2);
                if (dn == 1 && !two_n) || (dm == 1 && !two_m) {
                    continue;
                }
                let (n_base, m_base) = (nb + dn * T, (mb + dm) * T);
                for col in 0..T.min(m - m_base) {
                    let dst = out.0.add((m_base + col) * n + n_base);
                    if vector_epilogue() {
                        epilogue16(block, col, epi, n_base, dst);
                    } else {
                        for r in 0..T {
                            *dst.add(r) = bf16::from_f32(epi.apply(n_base + r, block[r * T + col]));
                        }
                    }
                }
            }
            mb += if two_m { 2 } else { 1 };
        }
        nb += if two_n { 2 * T } else { T };
    }
    asm!("tilerelease", options(nostack, nomem));
}

/// Whether the epilogue runs 16 lanes at a time (AVX-512F + AVX512-BF16, which every AMX CPU
/// so far has); profiled, the scalar `tanh` of the fused gelu was ~8 % of a bf16 step.
#[cfg(target_arch = "x86_64")]
fn vector_epilogue() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16"))
}

/// Column `col` of a stored C tile (`block[r * T + col]`, r = output column n_base + r) through
/// the epilogue (bias, then gelu, as `Epilogue::apply`), rounded to bf16 (nearest even) into
/// `dst[0..16]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn epilogue16(block: &[f32; T * T], col: usize, epi: &Epilogue, n_base: usize, dst: *mut bf16) {
    use std::arch::x86_64::*;
    let idx = _mm512_add_epi32(
        _mm512_setr_epi32(0, 16, 32, 48, 64, 80, 96, 112, 128, 144, 160, 176, 192, 208, 224, 240),
        _mm512_set1_epi32(col as i32),
    );
    let mut v = _mm512_i32gather_ps::<4>(idx, block.as_ptr());
    if let Some(b) = epi.bias {
        v = _mm512_add_ps(v, _mm512_loadu_ps(b.as_ptr().add(n_base)));
    }
    if epi.gelu {
        v = crate::kernels::simd::x86::gelu(v);
    }
    _mm256_storeu_si256(dst as *mut __m256i, std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(v)));
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn rows(_: &[bf16], _: usize, _: usize, _: &[bf16], _: usize, _: usize, _: usize, _: OutPtr, _: &Epilogue) {
    unreachable!("AMX is x86_64 only")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u32) -> Vec<bf16> {
        (0..len).map(|i| bf16::from_f32(((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 2001) as f32 / 1000.0 - 1.0)).collect()
    }

    #[test]
    fn matches_an_f64_dot_product_on_edge_shapes() {
        if !available() {
            eprintln!("no AMX here: nothing to check");
            return;
        }
        // Row counts that leave a single or partial m block, widths with a partial n pair and
        // a tail past the last multiple of 16 (handled by `tail`).
        for &(m, k, n) in &[(1, 32, 16), (3, 64, 48), (30, 256, 40), (17, 96, 35), (33, 2048, 64), (16, 32, 7)] {
            let (x, w) = (values(m * k, 1), values(n * k, 7));
            let dot = |i: usize, j: usize| (0..k).map(|t| x[i * k + t].to_f64() * w[j * k + t].to_f64()).sum::<f64>();
            let tail_start = n - n % T;
            // With a bias and gelu fused in, so the tail's shifted bias is checked too.
            let bias: Vec<f32> = (0..n).map(|j| j as f32 * 0.25 - 3.0).collect();
            let epi = Epilogue { bias: Some(&bias), gelu: true };
            let got = matmul_t(&x, &w, m, k, n, &epi, |rest, e| {
                let rows = rest.len() / k;
                (0..m).flat_map(|i| (0..rows).map(move |j| (i, j))).map(|(i, j)| e.apply(j, dot(i, tail_start + j) as f32)).collect()
            });
            for i in 0..m {
                for j in 0..n {
                    let want = epi.apply(j, dot(i, j) as f32) as f64;
                    let tol = 1e-2 * (1.0 + want.abs()); // bf16 output rounding: 2^-8 relative
                    assert!((got[i * n + j].to_f64() - want).abs() <= tol, "({m},{k},{n}) y[{i}][{j}] = {} vs {want}", got[i * n + j]);
                }
            }
        }
    }
}
