//! The one training loop every stage runs: epochs over its items in a seeded shuffled order,
//! cut into batches, one optimiser step per batch until the step budget is spent; a loss point
//! kept every `log_every` steps, and a resumable checkpoint every `CHECKPOINT_EVERY` steps.

use super::adamw::AdamW;
use super::config::StepLog;
use crate::error::Result;
use crate::progress::Progress;
use rand::{seq::SliceRandom, SeedableRng};

/// A resumable checkpoint this often (steps), so a long run survives an interruption.
pub const CHECKPOINT_EVERY: usize = 100;

pub struct Schedule<'a> {
    /// The stage's name in logs.
    pub stage: &'a str,
    /// Where progress goes, and whether the user asked to stop.
    pub progress: &'a dyn Progress,
    /// Steps in all (a resumed run continues from `opt.step`).
    pub steps: usize,
    pub batch: usize,
    pub seed: u64,
    pub log_every: usize,
}

impl<'a> Schedule<'a> {
    /// `spec`'s steps, batch, seed and logging.
    pub fn of(spec: &super::spec::TrainSpec, stage: &'a str, progress: &'a dyn Progress) -> Self {
        Schedule { stage, progress, steps: spec.train.steps, batch: spec.train.batch, seed: spec.train.seed, log_every: spec.log_every }
    }
}

/// Runs `step` on batches of `items` until `opt.step` reaches `schedule.steps`, pushing loss
/// points onto `curve`; `describe` is the progress line of a step, `checkpoint` writes a
/// resumable checkpoint (also when the user stops the run).
pub fn train<T: Clone>(
    schedule: &Schedule,
    opt: &mut AdamW,
    items: &[T],
    curve: &mut Vec<StepLog>,
    mut step: impl FnMut(&mut AdamW, &[T]) -> Result<StepLog>,
    describe: impl Fn(&StepLog) -> String,
    mut checkpoint: impl FnMut(&AdamW, &[StepLog]) -> Result<()>,
) -> Result<()> {
    let progress = schedule.progress;
    if items.is_empty() {
        crate::bail!("{}: no training items", schedule.stage);
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(schedule.seed ^ opt.step as u64);
    let mut order = items.to_vec();
    progress.begin(schedule.stage, schedule.steps as u64, opt.step as u64);
    while opt.step < schedule.steps {
        order.shuffle(&mut rng);
        for batch in order.chunks(schedule.batch.max(1)) {
            if opt.step >= schedule.steps {
                break;
            }
            if progress.cancelled() {
                checkpoint(opt, curve)?;
                progress.finish();
                return Err(crate::error::Error::Cancelled(format!(
                    "{} stopped after {} steps; the checkpoint written resumes it (--resume)",
                    schedule.stage, opt.step
                )));
            }
            let log = step(opt, batch)?;
            if !log.loss.is_finite() {
                progress.finish();
                crate::bail!(
                    "{}: the loss is {} at step {}; lower --lr (now {:e}) or check the data",
                    schedule.stage,
                    log.loss,
                    log.step,
                    log.lr
                );
            }
            progress.message(&describe(&log));
            progress.advance(1);
            if log.step % schedule.log_every.max(1) == 0 || log.step == 1 {
                curve.push(log);
                tracing::info!(
                    stage = schedule.stage,
                    step = log.step,
                    loss = log.loss,
                    frame = log.frame_loss,
                    traj = log.traj_loss,
                    "train"
                );
            }
            if log.step % CHECKPOINT_EVERY == 0 && log.step < schedule.steps {
                checkpoint(opt, curve)?;
            }
        }
    }
    progress.finish();
    Ok(())
}
