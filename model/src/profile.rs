//! Where a forward pass's time goes, by layer kind: the layers wrap their work in
//! [`timed`], which costs one thread-local read unless [`collect`] is running on the same
//! thread. A layer's ops run on the thread that called it (their kernels fan out underneath
//! and join before returning), so wall time per call is the layer's time, and a profile taken
//! on one thread never counts another thread's layers.

use std::cell::RefCell;
use std::time::Instant;

/// The layer kinds a profile tells apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Part {
    /// 3x3, stride 1 (the ResnetBlocks' convolutions, conv_in, conv_out).
    Conv3x3,
    /// 3x3 at stride 2 over the right/bottom-padded input (Downsample).
    ConvStrided,
    /// 3x3 over the nearest-x2 input (Upsample).
    ConvUpsampled,
    /// 1x1 (shortcuts, attention projections, quant convs).
    Conv1x1,
    /// Any other kernel size.
    ConvOther,
    /// GroupNorm, with the SiLU after it where fused.
    GroupNorm,
    /// Scores, softmax and the weighted values of the attention blocks (not their projections).
    Attention,
    /// Lookup-free quantisation: codes from latents and latents from codes.
    Quantizer,
}

impl Part {
    pub const ALL: [Part; 8] = [
        Part::Conv3x3,
        Part::ConvStrided,
        Part::ConvUpsampled,
        Part::Conv1x1,
        Part::ConvOther,
        Part::GroupNorm,
        Part::Attention,
        Part::Quantizer,
    ];

    pub fn label(self) -> &'static str {
        match self {
            Part::Conv3x3 => "conv 3x3",
            Part::ConvStrided => "conv 3x3 stride 2 (downsample)",
            Part::ConvUpsampled => "conv 3x3 on nearest x2 (upsample)",
            Part::Conv1x1 => "conv 1x1",
            Part::ConvOther => "conv, other kernel sizes",
            Part::GroupNorm => "GroupNorm (+ SiLU)",
            Part::Attention => "attention: scores, softmax, values",
            Part::Quantizer => "LFQ quantiser",
        }
    }

    /// The convolution kind of a (kh, kw) kernel read at `stride` over an input upsampled
    /// `upsample` times.
    pub fn of_conv((kh, kw): (usize, usize), stride: usize, upsample: usize) -> Part {
        match (kh, kw, stride, upsample) {
            (_, _, _, u) if u > 1 => Part::ConvUpsampled,
            (_, _, s, _) if s > 1 => Part::ConvStrided,
            (1, 1, ..) => Part::Conv1x1,
            (3, 3, ..) => Part::Conv3x3,
            _ => Part::ConvOther,
        }
    }
}

/// Calls, seconds and FLOPs (where the layer counts them) of one layer kind.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Entry {
    pub calls: u64,
    pub seconds: f64,
    pub flops: u64,
}

/// Per layer kind, what ran during one [`collect`]; kinds that did not run are absent.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Profile {
    pub parts: Vec<(Part, Entry)>,
}

impl Profile {
    fn add(&mut self, part: Part, seconds: f64, flops: u64) {
        let i = match self.parts.iter().position(|(p, _)| *p == part) {
            Some(i) => i,
            None => {
                self.parts.push((part, Entry::default()));
                self.parts.len() - 1
            }
        };
        let e = &mut self.parts[i].1;
        e.calls += 1;
        e.seconds += seconds;
        e.flops += flops;
    }

    /// Seconds in the profiled layers, all kinds together.
    pub fn seconds(&self) -> f64 {
        self.parts.iter().map(|(_, e)| e.seconds).sum()
    }
}

thread_local! {
    static ACTIVE: RefCell<Option<Profile>> = const { RefCell::new(None) };
}

/// `f()`, its wall time added to `part` (with `flops` of its result) if a [`collect`] runs on
/// this thread; a result whose `flops` is `None` (the layer did not run here after all) is not
/// counted.
pub fn timed<T>(part: Part, flops: impl FnOnce(&T) -> Option<u64>, f: impl FnOnce() -> T) -> T {
    if !ACTIVE.with(|a| a.borrow().is_some()) {
        return f();
    }
    let start = Instant::now();
    let out = f();
    let seconds = start.elapsed().as_secs_f64();
    if let Some(flops) = flops(&out) {
        ACTIVE.with(|a| {
            if let Some(p) = a.borrow_mut().as_mut() {
                p.add(part, seconds, flops)
            }
        });
    }
    out
}

/// `f()` and the profile of the layers it ran on this thread, in the order each kind first ran.
/// Nested inside another `collect`, the inner one takes its layers and the outer resumes after.
pub fn collect<T>(f: impl FnOnce() -> T) -> (T, Profile) {
    let outer = ACTIVE.with(|a| a.replace(Some(Profile::default())));
    let out = f();
    let profile = ACTIVE.with(|a| a.replace(outer)).unwrap_or_default();
    (out, profile)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layers_are_counted_only_inside_collect_and_only_on_its_thread() {
        timed(Part::GroupNorm, |_| Some(0), || ());
        let ((), p) = collect(|| {
            timed(Part::Conv3x3, |_| Some(10), || std::thread::sleep(std::time::Duration::from_millis(5)));
            timed(Part::Conv3x3, |_| Some(5), || ());
            timed(Part::GroupNorm, |_| Some(0), || ());
            std::thread::spawn(|| timed(Part::Attention, |_| Some(0), || ())).join().unwrap();
        });
        let kinds: Vec<Part> = p.parts.iter().map(|(k, _)| *k).collect();
        assert_eq!(kinds, [Part::Conv3x3, Part::GroupNorm]);
        let conv = p.parts[0].1;
        assert_eq!((conv.calls, conv.flops), (2, 15));
        assert!(conv.seconds >= 0.005, "{conv:?}");
        assert!(p.seconds() >= conv.seconds);
        // A layer that reports no result is not counted.
        assert!(collect(|| timed(Part::Conv3x3, |_| None, || ())).1.parts.is_empty());
        // Outside collect again: nothing is recorded.
        assert_eq!(collect(|| ()).1, Profile::default());
    }

    #[test]
    fn an_inner_collect_takes_its_own_layers_and_the_outer_goes_on() {
        let ((), outer) = collect(|| {
            timed(Part::Conv1x1, |_| Some(1), || ());
            let ((), inner) = collect(|| timed(Part::Quantizer, |_| Some(0), || ()));
            assert_eq!(inner.parts.len(), 1);
            timed(Part::Conv1x1, |_| Some(1), || ());
        });
        assert_eq!(outer.parts.len(), 1);
        assert_eq!(outer.parts[0].1.calls, 2);
    }

    #[test]
    fn conv_kinds_follow_kernel_stride_and_upsampling() {
        assert_eq!(Part::of_conv((3, 3), 1, 1), Part::Conv3x3);
        assert_eq!(Part::of_conv((3, 3), 2, 1), Part::ConvStrided);
        assert_eq!(Part::of_conv((3, 3), 1, 2), Part::ConvUpsampled);
        assert_eq!(Part::of_conv((1, 1), 1, 1), Part::Conv1x1);
        assert_eq!(Part::of_conv((5, 5), 1, 1), Part::ConvOther);
    }
}
