//! The error of the pipeline, training, evaluation and parity layers: what went wrong, with the
//! file, key or field it concerns. The model layers below keep candle's error (as
//! candle-transformers does), the scene reader its `SceneError`, the checkpoint reader its
//! `CheckpointError`; they convert into this one where they meet.
//!
//! `Context` adds what was being done to an error (`.context(..)`, `.with_context(|| ..)`) and
//! `bail!` returns a message, so call sites read as they would with anyhow.

use std::fmt::Display;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Scene(#[from] crate::world::io::SceneError),
    #[error(transparent)]
    Checkpoint(#[from] crate::weights::CheckpointError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    File(#[from] crate::files::FileError),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    #[error(transparent)]
    Image(#[from] image::ImageError),
    #[error(transparent)]
    ParseInt(#[from] std::num::ParseIntError),
    #[error("{0}")]
    Msg(String),
    /// The user asked to stop (Ctrl-C, SIGTERM); what was kept is said.
    #[error("{0}")]
    Cancelled(String),
    /// `source`, with what was being done when it happened.
    #[error("{what}")]
    Context {
        what: String,
        #[source]
        source: Box<Error>,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn msg(m: impl Display) -> Self {
        Error::Msg(m.to_string())
    }

    /// The whole chain on one line: "what: cause: cause".
    pub fn chain(&self) -> String {
        let mut out = self.to_string();
        let mut e: &dyn std::error::Error = self;
        while let Some(s) = e.source() {
            out.push_str(": ");
            out.push_str(&s.to_string());
            e = s;
        }
        out
    }
}

impl From<String> for Error {
    fn from(m: String) -> Self {
        Error::Msg(m)
    }
}

/// Adds what was being done to an error, or turns a `None` into one.
pub trait Context<T> {
    fn context(self, what: impl Display) -> Result<T>;
    fn with_context<D: Display>(self, what: impl FnOnce() -> D) -> Result<T>;
}

impl<T, E: Into<Error>> Context<T> for std::result::Result<T, E> {
    fn context(self, what: impl Display) -> Result<T> {
        self.map_err(|e| Error::Context { what: what.to_string(), source: Box::new(e.into()) })
    }
    fn with_context<D: Display>(self, what: impl FnOnce() -> D) -> Result<T> {
        self.map_err(|e| Error::Context { what: what().to_string(), source: Box::new(e.into()) })
    }
}

impl<T> Context<T> for Option<T> {
    fn context(self, what: impl Display) -> Result<T> {
        self.ok_or_else(|| Error::Msg(what.to_string()))
    }
    fn with_context<D: Display>(self, what: impl FnOnce() -> D) -> Result<T> {
        self.ok_or_else(|| Error::Msg(what().to_string()))
    }
}

/// Returns early with a formatted `Error::Msg`.
#[macro_export]
macro_rules! bail {
    ($($arg:tt)*) => {
        return Err($crate::error::Error::Msg(format!($($arg)*)).into())
    };
}

/// A formatted `Error::Msg`.
#[macro_export]
macro_rules! err {
    ($($arg:tt)*) => {
        $crate::error::Error::Msg(format!($($arg)*))
    };
}
