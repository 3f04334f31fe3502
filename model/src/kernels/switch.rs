//! Which of the project's kernels run: one `Kernels` value, all on by default. `uniworld bench
//! --kernel-ab` times the rollout with each off in one run; nothing else changes it.
//!
//! It is one process-wide value rather than an argument of every forward pass: the paths it
//! selects are chosen deep inside candle custom ops (rows, dtype, ISA), and a rollout never
//! mixes settings.

use std::sync::atomic::{AtomicU16, Ordering};

/// The kernels `Linear`, the attention, gelu and the tokenizer's convolutions may take instead
/// of candle's ops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Kernels {
    /// The few-row matmul (`small_m`) for the step loop's products.
    pub small_m: bool,
    /// Its broadcast form on AVX2 (else the dot form at every row count).
    pub broadcast: bool,
    /// bf16 products beyond the kernel's rows on candle's f32 gemm over widened copies.
    pub widened_gemm: bool,
    /// The prefill's many-row products on the register tiles (`large_m`).
    pub large_m: bool,
    /// The backbone's weights read as packed at load (`large_m::PackedLinear`), so every row
    /// count takes the tiles (else the plain W: the small-M kernel for a step's rows, the tiles
    /// packing W per call for the prefill's).
    pub packed: bool,
    /// The AMX tile unit for bf16 products (where the CPU has it).
    pub amx: bool,
    /// The fused attention kernel.
    pub attention: bool,
    /// The threaded vector gelu (else candle's scalar one).
    pub vector_gelu: bool,
    /// The tokenizer's im2col-band convolution (`conv`) instead of candle's conv2d.
    pub conv: bool,
    /// Its product on the conv's own register tiles (else the gemm crate behind the bands).
    pub conv_tiles: bool,
}

impl Kernels {
    pub const ALL: Kernels = Kernels {
        small_m: true,
        broadcast: true,
        widened_gemm: true,
        large_m: true,
        packed: true,
        amx: true,
        attention: true,
        vector_gelu: true,
        conv: true,
        conv_tiles: true,
    };
    pub const NONE: Kernels = Kernels {
        small_m: false,
        broadcast: false,
        widened_gemm: false,
        large_m: false,
        packed: false,
        amx: false,
        attention: false,
        vector_gelu: false,
        conv: false,
        conv_tiles: false,
    };

    fn bits(self) -> u16 {
        [
            self.small_m,
            self.broadcast,
            self.widened_gemm,
            self.amx,
            self.attention,
            self.vector_gelu,
            self.conv,
            self.conv_tiles,
            self.large_m,
            self.packed,
        ]
        .iter()
        .enumerate()
        .map(|(i, &on)| (on as u16) << i)
        .sum()
    }

    fn from_bits(b: u16) -> Kernels {
        let on = |i: u16| b & (1 << i) != 0;
        Kernels {
            small_m: on(0),
            broadcast: on(1),
            widened_gemm: on(2),
            amx: on(3),
            attention: on(4),
            vector_gelu: on(5),
            conv: on(6),
            conv_tiles: on(7),
            large_m: on(8),
            packed: on(9),
        }
    }
}

impl Default for Kernels {
    fn default() -> Self {
        Kernels::ALL
    }
}

static CURRENT: AtomicU16 = AtomicU16::new(0b11_1111_1111);

/// The kernels in use.
pub fn current() -> Kernels {
    Kernels::from_bits(CURRENT.load(Ordering::Relaxed))
}

/// Selects the kernels from here on (benchmarks; results stay within each path's tolerance).
pub fn select(k: Kernels) {
    CURRENT.store(k.bits(), Ordering::Relaxed);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_switch_round_trips_through_the_stored_value() {
        for b in 0..=0b11_1111_1111u16 {
            assert_eq!(Kernels::from_bits(b).bits(), b);
        }
        assert_eq!(Kernels::ALL.bits(), 0b11_1111_1111);
        assert_eq!(current(), Kernels::ALL, "all kernels on by default");
    }
}
