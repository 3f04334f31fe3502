//! What a matmul kernel does to each output before writing it: `+ bias[j]`, then gelu.

/// What the kernel does to each `(x · Wᵀ)[i][j]` before writing it: `+ bias[j]`, then gelu.
#[derive(Clone, Copy)]
pub struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    pub gelu: bool,
}

impl Epilogue<'_> {
    /// Nothing added.
    pub const NONE: Epilogue<'static> = Epilogue { bias: None, gelu: false };

    #[inline(always)]
    pub fn apply(&self, j: usize, v: f32) -> f32 {
        let v = match self.bias {
            Some(b) => v + b[j],
            None => v,
        };
        if self.gelu {
            crate::kernels::simd::scalar_gelu(v)
        } else {
            v
        }
    }

    /// The epilogue over output columns `j0..` stored transposed: `yt` holds column j0 + r as
    /// its row r of `m` values. The gelu is the vector one (`simd::gelu_in_place`, within 2e-7
    /// relative of `apply`'s).
    pub fn apply_to_columns(&self, j0: usize, yt: &mut [f32], m: usize) {
        for (r, col) in yt.chunks_exact_mut(m).enumerate() {
            if let Some(b) = self.bias {
                col.iter_mut().for_each(|v| *v += b[j0 + r]);
            }
            if self.gelu {
                crate::kernels::simd::gelu_in_place(col);
            }
        }
    }
}
