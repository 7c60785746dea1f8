//! # trellis-backends — target backends (reserved)
//!
//! Will hold the board profiles and one module per target: `tflite` (+ Edge TPU),
//! `tensorrt`, `dpu` and `finn`, each with options, a writer, an error enum, `emit` and
//! `dump`. The crate exists now so the workspace has its final shape; the backends arrive
//! with their own issues.
