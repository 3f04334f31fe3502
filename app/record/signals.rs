//! Ctrl-C, SIGTERM and SIGHUP: the first finishes the current pair (or training step, or
//! scene), flushes and closes a valid file; a second, while that is under way, removes every
//! unfinished output and exits at once. A server that keeps serving after the file is written
//! waits for the next press and ends normally on it.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

/// Outputs being written (`.partial` files), removed if the process is made to exit.
static UNFINISHED: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());
/// Set while the serving prompt waits for its press (which then ends the run normally).
static SERVING: AtomicBool = AtomicBool::new(false);

/// Exit status of a run ended by a second signal (128 + SIGINT).
const FORCED_EXIT: i32 = 130;

/// `path` is being written: remove it should the process be made to exit.
pub fn unfinished(path: &std::path::Path) {
    UNFINISHED.lock().unwrap_or_else(|e| e.into_inner()).push(path.to_path_buf());
}

/// `path` is complete (renamed) or already removed.
pub fn finished(path: &std::path::Path) {
    UNFINISHED.lock().unwrap_or_else(|e| e.into_inner()).retain(|p| p != path);
}

/// Set by Ctrl-C: finish the current pair, flush, close a valid file.
pub static STOP: AtomicBool = AtomicBool::new(false);
/// Ctrl-C presses so far. Waiting for "the next press" compares against a count read before the
/// prompt, so a press that lands between the prompt and the wait is not lost (a flag reset
/// after the prompt could swallow it and serve forever).
pub static CTRL_C_PRESSES: AtomicUsize = AtomicUsize::new(0);

/// The signal handler: stop the work and count the press; a second one while the first is
/// being honoured removes the unfinished outputs and exits.
pub fn on_ctrl_c() {
    let again = STOP.swap(true, Ordering::SeqCst);
    CTRL_C_PRESSES.fetch_add(1, Ordering::SeqCst);
    if again && !SERVING.load(Ordering::SeqCst) {
        for p in UNFINISHED.lock().unwrap_or_else(|e| e.into_inner()).drain(..) {
            let _ = std::fs::remove_file(p);
        }
        eprintln!("stopped again: unfinished outputs removed");
        std::process::exit(FORCED_EXIT);
    }
}

/// Runs `prompt` (which tells the user to press Ctrl-C), then blocks until a press made after
/// the prompt began, however soon after it lands.
pub fn wait_for_ctrl_c_after(prompt: impl FnOnce()) {
    SERVING.store(true, Ordering::SeqCst);
    let presses = CTRL_C_PRESSES.load(Ordering::SeqCst);
    prompt();
    while CTRL_C_PRESSES.load(Ordering::SeqCst) == presses {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    SERVING.store(false, Ordering::SeqCst);
}

/// Whether Ctrl-C was pressed.
pub fn stopped() -> bool {
    STOP.load(Ordering::SeqCst)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ctrl_c_right_after_the_serving_prompt_ends_the_wait() {
        // The press lands inside the prompt, before the wait loop starts: it must still count.
        let (done_tx, done_rx) = crossbeam_channel::bounded(1);
        std::thread::spawn(move || {
            wait_for_ctrl_c_after(on_ctrl_c);
            let _ = done_tx.send(());
        });
        assert!(done_rx.recv_timeout(std::time::Duration::from_secs(10)).is_ok(), "a press during the prompt was lost: still waiting");
    }
}
