fn main() { use rerun as _; use candle_nn as _; use clap as _; }
