//! What `uniworld bench` measures: the backbone's rollout per dtype against floors measured in
//! the same run (`rollout`), the small-M kernels' shapes, the recorder's overhead, and the
//! MagVIT-v2 tokenizer (`tokenizer`), and a whole rollout by phase (`pipeline`).

pub mod floor;
pub mod pipeline;
pub mod rollout;
pub mod tokenizer;
