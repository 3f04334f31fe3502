//! The one matrix product every convolution pass is made of, over the `gemm` crate, with each
//! operand read through its own strides so transposes (wᵀ, im2colᵀ) are never materialised.

/// A read-only matrix view: element (r, c) at `ptr + r·rs + c·cs`.
#[derive(Clone, Copy)]
pub(super) struct View {
    pub ptr: *const f32,
    pub rs: usize,
    pub cs: usize,
}

impl View {
    /// A row-major matrix with `rs` floats per row.
    pub fn rows(ptr: *const f32, rs: usize) -> Self {
        View { ptr, rs, cs: 1 }
    }

    /// The transpose of a row-major matrix with `rs` floats per row.
    pub fn transposed(ptr: *const f32, rs: usize) -> Self {
        View { ptr, rs: 1, cs: rs }
    }
}

pub(super) use crate::kernels::tiles::SharedOut;

/// dst (m, n; row-major, `dst_rs` floats per row) = lhs (m, k) · rhs (k, n), added onto dst's
/// contents when `accumulate`, on `threads` threads.
///
/// # Safety
/// dst must hold m rows of n at stride `dst_rs`, the views must stay inside their buffers for
/// (m, k) and (k, n), and no other thread may touch dst's m rows of n.
pub(super) unsafe fn gemm(
    dst: *mut f32,
    dst_rs: usize,
    lhs: View,
    rhs: View,
    (m, k, n): (usize, usize, usize),
    accumulate: bool,
    threads: usize,
) {
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    let s = |x: usize| x as isize;
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        s(dst_rs),
        accumulate,
        lhs.ptr,
        s(lhs.cs),
        s(lhs.rs),
        rhs.ptr,
        s(rhs.cs),
        s(rhs.rs),
        1.0,
        1.0,
        false,
        false,
        false,
        parallelism,
    )
}
