//! # trellis-perception — the robot-side runtime (reserved)
//!
//! Will hold what a robot runs beside the network: box decoding, NMS, tiling, VOC metrics,
//! the ripeness classifier and the 3D fruit-localisation estimators. It knows nothing of the
//! IR, so a robot links it without the compiler. The code arrives with its own issues.
