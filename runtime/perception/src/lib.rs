//! # trellis-perception — the robot-side runtime
//!
//! What a harvesting robot runs beside the network. It knows nothing of the compiler's IR,
//! so a robot links it alone.
//!
//! - [`localise`]: 3D fruit localisation from an eye-in-hand monocular camera (thesis
//!   chapter 4): the camera model, the MonoVisual3DFilter histogram filter, the
//!   best-viewpoint estimator with its extended Kalman filter, their ensemble, the
//!   observation-file contract and a bounding-box-camera simulator.
//!
//! - [`metrics`]: Pascal VOC detection metrics (annotation and detection readers, matching,
//!   all-point AP, totals).
//!
//! - [`decode`]: detector output decoding driven by a model card, and NMS.
//! - [`tiling`]: S×S tiles with overlap, and merging their detections over the seams.
//! - [`ripeness`]: the HSV hue + Gaussian-mixture ripeness classifier.
//!
//! `trellis eval` arrives with its own issue.

pub mod decode;
pub mod localise;
pub mod metrics;
pub mod preprocess;
pub mod ripeness;
pub mod tiling;
