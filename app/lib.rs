pub use uniworld_model as model;
