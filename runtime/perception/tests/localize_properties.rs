//! Property: from any finite observation file that validates — any camera, poses,
//! orientations and boxes, in the image or beyond it — every estimator either refuses
//! with an error or returns fruits whose position, covariance and confidence are finite.
//! Never a NaN or an infinity from finite input.

use proptest::prelude::*;
use trellis_perception::localise::observation::{LocalizeOptions, Method, Observation, localize};

fn finite_box() -> impl Strategy<Value = [f64; 4]> {
    (
        -200.0f64..900.0,
        -200.0f64..700.0,
        0.5f64..400.0,
        0.5f64..400.0,
    )
        .prop_map(|(u, v, w, h)| [u, v, u + w, v + h])
}

fn view() -> impl Strategy<Value = serde_json::Value> {
    (
        prop::array::uniform3(-1.0f64..1.0),
        prop::array::uniform4(-1.0f64..1.0),
        prop::collection::vec(finite_box(), 0..5),
    )
        .prop_filter("a rotation", |(_, q, _)| q.iter().map(|c| c * c).sum::<f64>() > 1e-3)
        .prop_map(|(position, orientation, boxes)| {
            serde_json::json!({
                "position": position,
                "orientation": orientation,
                "detections": boxes.iter().map(|b| serde_json::json!({"bbox": b})).collect::<Vec<_>>(),
            })
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn finite_observations_give_finite_fruits(
        width in 32u32..1280,
        height in 32u32..960,
        hfov in 20.0f64..120.0,
        views in prop::collection::vec(view(), 1..5),
        objects in prop::option::of(1usize..6),
    ) {
        let mut file = serde_json::json!({
            "camera": {"width": width, "height": height, "hfov_deg": hfov},
            "views": views,
        });
        if let Some(n) = objects {
            file["objects"] = n.into();
        }
        let Ok(obs) = Observation::parse(&file.to_string()) else {
            return Ok(());
        };
        for method in [Method::Histogram, Method::Ekf, Method::Ensemble] {
            let opts = LocalizeOptions { method, resolution: Some(0.05), ..LocalizeOptions::default() };
            if let Ok(found) = localize(&obs, &opts) {
                for o in &found.objects {
                    prop_assert!(o.position.iter().all(|v| v.is_finite()), "{:?}: position {:?}", method, o.position);
                    prop_assert!(o.covariance.iter().all(|v| v.is_finite()), "{:?}: covariance {:?}", method, o.covariance);
                    prop_assert!(o.confidence.is_finite(), "{:?}: confidence {}", method, o.confidence);
                }
            }
        }
    }
}
