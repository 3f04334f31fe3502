//! Progress bars on stderr for the library's long work (`uniworld_model::progress::Progress`),
//! and Ctrl-C as its cancellation.

use indicatif::{ProgressBar, ProgressStyle};
use std::sync::Mutex;
use uniworld_model::progress::Progress;

/// One bar per phase, drawn while the phase runs.
#[derive(Default)]
pub struct Bars {
    bar: Mutex<Option<ProgressBar>>,
}

fn style(phase: &str) -> ProgressStyle {
    let template = match phase {
        "data" => "data [{bar:30}] {pos}/{len} scenes {elapsed_precise}".to_string(),
        "eval" => "eval [{bar:30}] {pos}/{len} scenes {elapsed_precise} (eta {eta})".to_string(),
        other => format!("{other} [{{bar:30}}] {{pos}}/{{len}} {{msg}} {{elapsed_precise}} (eta {{eta}})"),
    };
    ProgressStyle::with_template(&template).unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> ")
}

impl Bars {
    fn with(&self, f: impl FnOnce(&ProgressBar)) {
        if let Some(b) = self.bar.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
            f(b)
        }
    }
}

impl Progress for Bars {
    fn begin(&self, phase: &str, total: u64, done: u64) {
        let bar = ProgressBar::new(total).with_style(style(phase));
        bar.set_position(done);
        if let Some(old) = self.bar.lock().unwrap_or_else(|e| e.into_inner()).replace(bar) {
            old.finish_and_clear();
        }
    }
    fn advance(&self, units: u64) {
        self.with(|b| b.inc(units));
    }
    fn message(&self, msg: &str) {
        let msg = msg.to_string();
        self.with(|b| b.set_message(msg));
    }
    fn finish(&self) {
        if let Some(b) = self.bar.lock().unwrap_or_else(|e| e.into_inner()).take() {
            b.finish_and_clear();
        }
    }
    fn cancelled(&self) -> bool {
        crate::record::signals::stopped()
    }
}
