//! 3D fruit localisation from a monocular eye-in-hand camera (thesis chapter 4).
//!
//! - [`camera`]: pinhole intrinsics and camera poses (body and optical frames).
//! - [`histogram`]: the MonoVisual3DFilter, a histogram filter over a voxel grid
//!   (eqs. 4.1–4.6, Algorithm 1).
//! - [`objects`]: turning the filtered grid into fruits: connected support, ghost rejection,
//!   k-means and geometric or weighted centres (eqs. 4.9–4.10).
//! - [`fit`]: fitting a sphere to the boxes it explains (the hypothesis test of ghost handling).
//! - [`optim`]: a small augmented-Lagrangian optimiser for smooth constrained problems.
//! - [`bve`]: the best-viewpoint estimator (eqs. 4.15–4.43).
//! - [`ekf`]: the extended Kalman filter with the range measurement (eqs. 4.44–4.54).
//! - [`ensemble`]: fusing estimates by their covariances.
//! - [`observation`]: the observation file (`trellis localize`) and the three methods on it.
//! - [`scene`]: plant scenes (trusses, bunches, walls, leaves) and the occlusion-aware camera.
//! - [`sim`]: the bounding-box-camera simulator and the error metrics (eqs. 4.11–4.14).

pub mod bve;
pub mod camera;
pub mod ekf;
pub mod ensemble;
pub mod fit;
pub mod histogram;
pub mod objects;
pub mod observation;
pub mod optim;
pub mod scene;
pub mod sim;
mod verify;

use thiserror::Error;

/// What can go wrong when localising: every message names the field or value at fault.
#[derive(Debug, Error)]
pub enum LocaliseError {
    /// A field of an input (observation or world file, or an option) is invalid.
    #[error("{field}: {reason}")]
    Invalid {
        /// The field, as a JSON path such as `views[2].orientation`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The file is not valid JSON or does not have the expected structure.
    #[error("{0}")]
    Parse(String),
}

impl LocaliseError {
    /// An [`LocaliseError::Invalid`] for `field`.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        LocaliseError::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Result alias for this module.
pub type Result<T> = std::result::Result<T, LocaliseError>;

/// A 3-vector in metres (base frame unless stated otherwise).
pub type Vec3 = nalgebra::Vector3<f64>;
/// A 3×3 matrix (rotations, covariances).
pub type Mat3 = nalgebra::Matrix3<f64>;
