//! Progress of long work (training, evaluation, a rollout), reported to whoever drives it: the
//! CLI draws bars and turns Ctrl-C into `cancelled`; library users and tests pass `Silent`.

pub trait Progress: Sync {
    /// A phase starts: `total` units of work, `done` of them done already (a resumed run).
    fn begin(&self, _phase: &str, _total: u64, _done: u64) {}
    fn advance(&self, _units: u64) {}
    /// A short status line (the loss, the time being predicted).
    fn message(&self, _msg: &str) {}
    /// The phase is over.
    fn finish(&self) {}
    /// Whether the user asked to stop; long loops check it between units of work.
    fn cancelled(&self) -> bool {
        false
    }
}

/// Reports nothing, never cancels.
pub struct Silent;

impl Progress for Silent {}
