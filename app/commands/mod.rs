//! One file per subcommand: its arguments and what it runs. Commands share the argument groups
//! of `cli` and the session launcher of `record::launch`, never each other.

pub mod bench;
pub mod checkpoint;
pub mod compare;
pub mod demo;
pub mod eval;
pub mod layout;
pub mod parity;
pub mod record;
pub mod roundtrip;
pub mod score;
pub mod step;
pub mod synth;
pub mod train;
