//! # trellis-backends — board profiles and target backends
//!
//! [`boards`] holds the board profiles (data under `backends/boards/`). One module per
//! target, each with options, a writer, an error enum, `emit` and `dump`: [`tflite`]
//! (with the Edge TPU profile) so far; `tensorrt`, `dpu` and `finn` arrive with their
//! own issues.

pub mod boards;
pub mod tflite;
