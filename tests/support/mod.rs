//! Child processes that cannot stall a test run: each has a deadline, past which it is killed
//! and the test fails with what it printed. A child is also killed when its test fails early.

#![allow(dead_code)] // each test binary uses its own part of this module

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, ExitStatus};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

pub struct Watched {
    child: Child,
    deadline: Instant,
    what: String,
}

/// A child's output, line by line, read on its own thread so that waiting for a line can time out.
pub struct Lines {
    rx: Receiver<String>,
    deadline: Instant,
    what: String,
    pub seen: Vec<String>,
}

impl Watched {
    /// Starts `cmd`; the child must be done within `limit`.
    pub fn spawn(cmd: &mut Command, limit: Duration) -> Self {
        let what = format!("{cmd:?}");
        let child = cmd.spawn().unwrap_or_else(|e| panic!("starting {what}: {e}"));
        Self { child, deadline: Instant::now() + limit, what }
    }

    pub fn id(&self) -> u32 {
        self.child.id()
    }

    pub fn stdin(&mut self) -> &mut Option<std::process::ChildStdin> {
        &mut self.child.stdin
    }

    /// The piped stdout as lines (panics if stdout was not piped).
    pub fn stdout_lines(&mut self) -> Lines {
        let out = self.child.stdout.take().expect("stdout piped");
        self.lines(out)
    }

    /// The piped stderr as lines (panics if stderr was not piped).
    pub fn stderr_lines(&mut self) -> Lines {
        let err = self.child.stderr.take().expect("stderr piped");
        self.lines(err)
    }

    fn lines(&self, stream: impl Read + Send + 'static) -> Lines {
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stream).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Lines { rx, deadline: self.deadline, what: self.what.clone(), seen: Vec::new() }
    }

    /// Waits for the exit; past the deadline the child is killed and the test fails.
    pub fn wait(&mut self) -> ExitStatus {
        loop {
            if let Some(status) = self.child.try_wait().expect("polling the child") {
                return status;
            }
            if Instant::now() > self.deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!("{} did not exit before its deadline; killed", self.what);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Watched {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

impl Lines {
    /// The next line, or None once the stream has closed; panics at the deadline.
    pub fn next_line(&mut self) -> Option<String> {
        let left = self.deadline.saturating_duration_since(Instant::now());
        match self.rx.recv_timeout(left) {
            Ok(line) => {
                self.seen.push(line.clone());
                Some(line)
            }
            Err(RecvTimeoutError::Disconnected) => None,
            Err(RecvTimeoutError::Timeout) => {
                panic!("{} printed no further line before its deadline; so far:\n{}", self.what, self.seen.join("\n"))
            }
        }
    }

    /// Reads until a line containing `needle`; panics if the stream closes first.
    pub fn until(&mut self, needle: &str) -> String {
        while let Some(line) = self.next_line() {
            if line.contains(needle) {
                return line;
            }
        }
        panic!("{} closed its output without printing `{needle}`:\n{}", self.what, self.seen.join("\n"));
    }

    /// Everything left, up to the stream's close.
    pub fn rest(&mut self) -> Vec<String> {
        let start = self.seen.len();
        while self.next_line().is_some() {}
        self.seen[start..].to_vec()
    }
}

/// The project's Python (`.venv/bin/python`, with scripts/requirements.txt), made by
/// `scripts/setup.sh` on first use when it is missing; `UNIWORLD_PYTHON` overrides it.
#[allow(dead_code)]
pub fn python() -> std::path::PathBuf {
    static READY: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    READY
        .get_or_init(|| {
            if let Ok(p) = std::env::var("UNIWORLD_PYTHON") {
                return p.into();
            }
            let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
            let venv = root.join(".venv/bin/python");
            if !venv.exists() {
                let o = Command::new("bash").arg(root.join("scripts/setup.sh")).output().expect("bash runs");
                assert!(o.status.success(), "scripts/setup.sh failed: {}", String::from_utf8_lossy(&o.stderr));
            }
            venv
        })
        .clone()
}
