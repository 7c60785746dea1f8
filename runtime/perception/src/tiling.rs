//! Tiling (thesis §3.2.1.1): split an image into S×S tiles with a minimum overlap, map each
//! tile's detections back to the image, and merge them across tiles with NMS over the seams.
//!
//! Tile origins along an axis step by round(S·(1 − overlap)); the last tile is flush with the
//! edge, so neighbours overlap by at least `overlap` (an image smaller than S is one tile at
//! the origin). This is exactly the split the model zoo's datasets use.

use crate::decode::{Detection, NmsConfig, nms};

/// Tile origins along one axis of length `size`.
pub fn origins(size: usize, tile: usize, overlap: f64) -> Vec<usize> {
    let stride = ((tile as f64) * (1.0 - overlap)).round().max(1.0) as usize;
    if size <= tile {
        return vec![0];
    }
    let mut xs: Vec<usize> = (0..=size - tile).step_by(stride).collect();
    if xs.last().is_some_and(|&x| x + tile < size) {
        xs.push(size - tile);
    }
    xs
}

/// The tiles of a `width`×`height` image: (x, y) origins, rows first.
pub fn tiles(width: usize, height: usize, tile: usize, overlap: f64) -> Vec<(usize, usize)> {
    let (xs, ys) = (
        origins(width, tile, overlap),
        origins(height, tile, overlap),
    );
    ys.iter()
        .flat_map(|&y| xs.iter().map(move |&x| (x, y)))
        .collect()
}

/// Maps per-tile detections (tile pixel coordinates) to the image and merges them: NMS with
/// `cfg` over all tiles, so a fruit on a seam, seen by two tiles, is reported once.
pub fn merge(per_tile: &[((usize, usize), Vec<Detection>)], cfg: &NmsConfig) -> Vec<Detection> {
    let mut all = Vec::new();
    for ((x, y), dets) in per_tile {
        let (dx, dy) = (*x as f64, *y as f64);
        for d in dets {
            all.push(Detection {
                bbox: [
                    d.bbox[0] + dx,
                    d.bbox[1] + dy,
                    d.bbox[2] + dx,
                    d.bbox[3] + dy,
                ],
                ..*d
            });
        }
    }
    nms(all, cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_thesis_split_of_a_1280_by_720_image() {
        // stride 240, last tile flush: 6 × 3 tiles, overlaps ≥ 20 %
        assert_eq!(origins(1280, 300, 0.2), vec![0, 240, 480, 720, 960, 980]);
        assert_eq!(origins(720, 300, 0.2), vec![0, 240, 420]);
        assert_eq!(tiles(1280, 720, 300, 0.2).len(), 18);
        assert_eq!(origins(300, 300, 0.2), vec![0]);
        assert_eq!(origins(200, 300, 0.2), vec![0]);
        for w in [301usize, 555, 1920] {
            let o = origins(w, 300, 0.2);
            assert_eq!(*o.last().unwrap() + 300, w);
            for p in o.windows(2) {
                assert!(300 - (p[1] - p[0]) >= 60, "{o:?}");
            }
        }
    }

    #[test]
    fn a_fruit_on_a_seam_is_reported_once() {
        let cfg = NmsConfig {
            iou: 0.5,
            score_threshold: 0.0,
            top_k: 100,
            per_class: true,
        };
        let d = |s: f64, b: [f64; 4]| Detection {
            class: 0,
            score: s,
            bbox: b,
        };
        // the same fruit at image x 250–290 seen by tile 0 and tile 240
        let merged = merge(
            &[
                ((0, 0), vec![d(0.9, [250.0, 10.0, 290.0, 50.0])]),
                (
                    (240, 0),
                    vec![
                        d(0.8, [10.0, 10.0, 50.0, 50.0]),
                        d(0.7, [100.0, 0.0, 140.0, 40.0]),
                    ],
                ),
            ],
            &cfg,
        );
        assert_eq!(merged.len(), 2);
        assert_eq!(merged[0].bbox, [250.0, 10.0, 290.0, 50.0]);
        assert_eq!(merged[1].bbox, [340.0, 0.0, 380.0, 40.0]);
    }
}
