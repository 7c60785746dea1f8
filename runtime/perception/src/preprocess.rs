//! Image preprocessing: from a PNG or JPEG file to the network's input tensor.
//!
//! A [`PreprocessSpec`] is the contract between calibration, evaluation and the robot: the
//! same spec is stored with every quantised model and deployment bundle, so all three feed
//! the network identically. A pixel `p` (0–255) of each channel becomes
//! `(p · scale − mean[c]) / std[c]`, computed in f32 in that order. `size` is
//! `[width, height]`. `stretch` resizes to the size bilinearly, bit for bit as Pillow's
//! `BILINEAR` resize (the zoo's training scripts' resize; antialiased when shrinking);
//! `letterbox` scales to fit, keeping the aspect ratio, and pads with `pad_value`
//! centred. An image already at the size is used as is. With `tile`, an image is cut into
//! `tile × tile` crops with the thesis' overlap rule (see [`crate::tiling`]), each crop one
//! sample.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Tensor layout of the network input.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Layout {
    /// Channels first.
    #[serde(rename = "NCHW")]
    Nchw,
    /// Channels last.
    #[serde(rename = "NHWC")]
    Nhwc,
}

/// Channel order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Colour {
    /// Red, green, blue.
    #[serde(rename = "RGB")]
    Rgb,
    /// Blue, green, red (OpenCV's order).
    #[serde(rename = "BGR")]
    Bgr,
}

/// How an image is brought to the network's size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResizeMode {
    /// Resize both axes independently.
    Stretch,
    /// Fit inside, keep the aspect ratio, pad the rest.
    Letterbox,
}

/// Tiling of large images before preprocessing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Tiling {
    /// Tile side in pixels.
    pub size: usize,
    /// Overlap between neighbouring tiles, as a fraction of the tile (0 ≤ overlap < 1).
    pub overlap: f64,
}

/// The preprocessing a network expects.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessSpec {
    /// Input layout.
    pub layout: Layout,
    /// Channel order.
    pub colour: Colour,
    /// Resize mode.
    pub resize: ResizeMode,
    /// `[width, height]` of the network input.
    pub size: [usize; 2],
    /// Multiplier applied to each 0–255 pixel first.
    pub scale: f32,
    /// Per-channel mean subtracted after scaling (in the spec's channel order).
    #[serde(default = "zeros")]
    pub mean: [f32; 3],
    /// Per-channel divisor applied last.
    #[serde(default = "ones")]
    pub std: [f32; 3],
    /// Pixel value of letterbox padding.
    #[serde(default)]
    pub pad_value: u8,
    /// Optional tiling.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tile: Option<Tiling>,
    /// A human-readable formula (ignored; model cards carry one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub formula: Option<String>,
}

fn zeros() -> [f32; 3] {
    [0.0; 3]
}

fn ones() -> [f32; 3] {
    [1.0; 3]
}

/// Why an image could not be preprocessed.
#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    /// The file could not be read or decoded.
    #[error("{path}: {message}")]
    Decode {
        /// The image file.
        path: String,
        /// The decoder's message.
        message: String,
    },
    /// The spec is inconsistent.
    #[error("preprocessing spec: {0}")]
    Spec(String),
}

/// An 8-bit RGB image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `width · height · 3` bytes, RGB.
    pub data: Vec<u8>,
}

/// Largest image side accepted (a guard against decompression bombs).
pub const MAX_SIDE: usize = 16_384;

/// Decodes a PNG or JPEG file to RGB.
pub fn load_image(path: &Path) -> Result<RgbImage, PreprocessError> {
    let err = |m: String| PreprocessError::Decode {
        path: path.display().to_string(),
        message: m,
    };
    let mut reader = image::ImageReader::open(path)
        .map_err(|e| err(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| err(e.to_string()))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_SIDE as u32);
    limits.max_image_height = Some(MAX_SIDE as u32);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| err(e.to_string()))?.to_rgb8();
    Ok(RgbImage {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.into_raw(),
    })
}

/// `(width, height)` of an image file, read from its header.
pub fn image_size(path: &Path) -> Result<(usize, usize), PreprocessError> {
    image::image_dimensions(path)
        .map(|(w, h)| (w as usize, h as usize))
        .map_err(|e| PreprocessError::Decode {
            path: path.display().to_string(),
            message: e.to_string(),
        })
}

impl RgbImage {
    /// The `w × h` crop at `(x, y)` (clipped to the image, padded with zeros beyond it).
    pub fn crop(&self, x: usize, y: usize, w: usize, h: usize) -> RgbImage {
        let mut data = vec![0u8; w * h * 3];
        for r in 0..h.min(self.height.saturating_sub(y)) {
            let n = w.min(self.width.saturating_sub(x));
            let src = ((y + r) * self.width + x) * 3;
            data[r * w * 3..r * w * 3 + n * 3].copy_from_slice(&self.data[src..src + n * 3]);
        }
        RgbImage {
            width: w,
            height: h,
            data,
        }
    }

    /// Bilinear resize exactly as Pillow's `Image.resize(size, Image.BILINEAR)` computes
    /// it, the resize the zoo's training and evaluation scripts use: see `Taps::new`.
    /// The horizontal pass runs first, to u8, over only the rows the vertical pass reads.
    pub fn resize(&self, w: usize, h: usize) -> RgbImage {
        if (w, h) == (self.width, self.height) {
            return self.clone();
        }
        let rows = Taps::new(self.height, h);
        let cols = Taps::new(self.width, w);
        // the source rows the vertical pass reads, first to last
        let first = rows.bounds[0].0;
        let last = rows
            .bounds
            .last()
            .map_or(first, |&(start, len)| start + len);
        // Pillow's horizontal pass, skipped when the width is unchanged
        let mut across = vec![0u8; (last - first) * w * 3];
        if w == self.width {
            across.copy_from_slice(&self.data[first * w * 3..last * w * 3]);
        } else {
            for (r, out) in across.chunks_exact_mut(w * 3).enumerate() {
                let row = &self.data[(first + r) * self.width * 3..][..self.width * 3];
                for (ox, px) in out.chunks_exact_mut(3).enumerate() {
                    let (start, k) = cols.of(ox);
                    for (c, v) in px.iter_mut().enumerate() {
                        *v = Taps::apply(k, |i| row[(start + i) * 3 + c]);
                    }
                }
            }
        }
        if h == self.height {
            // Pillow skips the vertical pass of an unchanged height
            return RgbImage {
                width: w,
                height: h,
                data: across,
            };
        }
        let mut data = vec![0u8; w * h * 3];
        for (oy, out) in data.chunks_exact_mut(w * 3).enumerate() {
            let (start, k) = rows.of(oy);
            for (i, v) in out.iter_mut().enumerate() {
                *v = Taps::apply(k, |t| across[(start - first + t) * w * 3 + i]);
            }
        }
        RgbImage {
            width: w,
            height: h,
            data,
        }
    }
}

/// Fixed-point fraction bits of Pillow's 8-bit resampling coefficients.
const PRECISION_BITS: u32 = 22;

/// One axis of a Pillow bilinear resample: for each output position, the first source
/// position it reads and its fixed-point weights.
struct Taps {
    /// (first source index, number of taps) per output position.
    bounds: Vec<(usize, usize)>,
    /// `ksize` weights per output position, the unused ones zero.
    weights: Vec<i32>,
    ksize: usize,
}

impl Taps {
    /// Pillow's bilinear coefficients for resampling an axis of `from` pixels to `to`:
    /// output pixel `o` is centred at `c = (o + ½)·s` in the source, `s = from / to`; a
    /// triangle filter of support `f = max(s, 1)` (widened when shrinking, so that every
    /// source pixel counts) weighs source pixel `i` by `max(0, 1 − |i + ½ − c| / f)` over
    /// `i` from `⌊c − f + ½⌋` to `⌊c + f + ½⌋ − 1` within the image, normalised to sum 1
    /// and rounded to 22 fraction bits (half away from zero). [`Taps::apply`] adds `½` in
    /// those bits to the integer sum of pixels × weights, shifts the bits away and clamps
    /// to 0–255.
    fn new(from: usize, to: usize) -> Taps {
        let scale = from as f64 / to as f64;
        let filterscale = scale.max(1.0);
        let support = filterscale;
        let ksize = support.ceil() as usize * 2 + 1;
        let mut bounds = Vec::with_capacity(to);
        let mut weights = vec![0i32; to * ksize];
        let mut k = vec![0f64; ksize];
        let ss = 1.0 / filterscale;
        for o in 0..to {
            let centre = (o as f64 + 0.5) * scale;
            // C's conversion: truncation toward zero
            let lo = ((centre - support + 0.5) as i64).max(0) as usize;
            let hi = ((centre + support + 0.5) as i64).min(from as i64) as usize;
            let n = hi.saturating_sub(lo).min(ksize);
            let mut total = 0.0;
            for (x, kx) in k[..n].iter_mut().enumerate() {
                let d = ((x + lo) as f64 - centre + 0.5) * ss;
                *kx = (1.0 - d.abs()).max(0.0);
                total += *kx;
            }
            for (kx, wx) in k[..n].iter().zip(&mut weights[o * ksize..]) {
                let v = if total != 0.0 { kx / total } else { *kx };
                let f = v * f64::from(1u32 << PRECISION_BITS);
                *wx = if v < 0.0 {
                    (f - 0.5) as i32
                } else {
                    (f + 0.5) as i32
                };
            }
            bounds.push((lo, n));
        }
        Taps {
            bounds,
            weights,
            ksize,
        }
    }

    /// Output position `o`'s first source index and weights.
    fn of(&self, o: usize) -> (usize, &[i32]) {
        let (start, len) = self.bounds[o];
        (start, &self.weights[o * self.ksize..][..len])
    }

    /// The rounded, clamped weighted sum of `src(0..k.len())`.
    fn apply(k: &[i32], src: impl Fn(usize) -> u8) -> u8 {
        let sum = k
            .iter()
            .enumerate()
            .fold(1i32 << (PRECISION_BITS - 1), |s, (i, &w)| {
                s.wrapping_add(i32::from(src(i)).wrapping_mul(w))
            });
        (sum >> PRECISION_BITS).clamp(0, 255) as u8
    }
}

impl PreprocessSpec {
    /// Checks the spec's numbers.
    pub fn validate(&self) -> Result<(), PreprocessError> {
        let [w, h] = self.size;
        if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
            return Err(PreprocessError::Spec(format!(
                "size {w}×{h} is outside 1..={MAX_SIDE}"
            )));
        }
        if !self.scale.is_finite() || self.std.iter().any(|s| !s.is_finite() || *s == 0.0) {
            return Err(PreprocessError::Spec(
                "scale must be finite and every std non-zero".into(),
            ));
        }
        if let Some(t) = self.tile
            && (t.size == 0 || t.size > MAX_SIDE || !(0.0..1.0).contains(&t.overlap))
        {
            return Err(PreprocessError::Spec(format!(
                "tile {} with overlap {} (need 1..={MAX_SIDE} and 0 ≤ overlap < 1)",
                t.size, t.overlap
            )));
        }
        Ok(())
    }

    /// The input shape this spec produces (batch 1).
    pub fn shape(&self) -> Vec<usize> {
        let [w, h] = self.size;
        match self.layout {
            Layout::Nchw => vec![1, 3, h, w],
            Layout::Nhwc => vec![1, h, w, 3],
        }
    }

    /// The network input for one image (or tile).
    pub fn tensor(&self, img: &RgbImage) -> Vec<f32> {
        let [w, h] = self.size;
        let fitted = match self.resize {
            ResizeMode::Stretch => img.resize(w, h),
            ResizeMode::Letterbox => {
                let r = (w as f64 / img.width as f64).min(h as f64 / img.height as f64);
                let nw = ((img.width as f64 * r).round() as usize).clamp(1, w);
                let nh = ((img.height as f64 * r).round() as usize).clamp(1, h);
                let inner = img.resize(nw, nh);
                let mut canvas = RgbImage {
                    width: w,
                    height: h,
                    data: vec![self.pad_value; w * h * 3],
                };
                let (ox, oy) = ((w - nw) / 2, (h - nh) / 2);
                for r in 0..nh {
                    let dst = ((oy + r) * w + ox) * 3;
                    canvas.data[dst..dst + nw * 3]
                        .copy_from_slice(&inner.data[r * nw * 3..(r + 1) * nw * 3]);
                }
                canvas
            }
        };
        let mut out = vec![0f32; w * h * 3];
        for i in 0..w * h {
            for c in 0..3 {
                let src = match self.colour {
                    Colour::Rgb => c,
                    Colour::Bgr => 2 - c,
                };
                let p = fitted.data[i * 3 + src] as f32;
                let v = (p * self.scale - self.mean[c]) / self.std[c];
                match self.layout {
                    Layout::Nchw => out[c * w * h + i] = v,
                    Layout::Nhwc => out[i * 3 + c] = v,
                }
            }
        }
        out
    }

    /// How many samples an image of `(width, height)` gives.
    pub fn samples_per_image(&self, (width, height): (usize, usize)) -> usize {
        match self.tile {
            None => 1,
            Some(t) => crate::tiling::tiles(width, height, t.size, t.overlap).len(),
        }
    }

    /// The samples one image gives: the whole image, or one per tile.
    pub fn samples(&self, img: &RgbImage) -> Vec<Vec<f32>> {
        match self.tile {
            None => vec![self.tensor(img)],
            Some(t) => crate::tiling::tiles(img.width, img.height, t.size, t.overlap)
                .into_iter()
                .map(|(x, y)| self.tensor(&img.crop(x, y, t.size, t.size)))
                .collect(),
        }
    }
}

/// The image files (`.png`, `.jpg`, `.jpeg`, any case) in `dir` and its sub-folders (a
/// classification set keeps one folder per class), sorted by path. Symbolic links are not
/// followed.
pub fn image_files(dir: &Path) -> std::io::Result<Vec<std::path::PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d)? {
            let e = e?;
            let ft = e.file_type()?;
            let p = e.path();
            if ft.is_dir() {
                stack.push(p);
            } else if ft.is_file()
                && p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg")
                })
            {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Calibration and evaluation images decode to the same pixels on every CPU: the JPEG
    /// decoder's SIMD paths (AVX2 IDCT, colour conversion and chroma upsampling, chosen at
    /// run time) give exactly its portable integer paths' bytes.
    #[test]
    fn jpeg_decoding_does_not_depend_on_the_cpu() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/data");
        let mut checked = 0;
        for png in ["tomato/calib", "vineyard/calib"]
            .iter()
            .flat_map(|d| image_files(&dir.join(d)).unwrap().into_iter().take(3))
        {
            let img = image::open(&png).unwrap().to_rgb8();
            for quality in [50, 90] {
                let mut jpeg = Vec::new();
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality)
                    .encode_image(&img)
                    .unwrap();
                let path = std::env::temp_dir()
                    .join(format!("trellis_jpeg_{}_{quality}.jpg", std::process::id()));
                std::fs::write(&path, &jpeg).unwrap();
                let ours = load_image(&path).unwrap();
                std::fs::remove_file(&path).unwrap();
                let opts = zune_core::options::DecoderOptions::default()
                    .set_use_unsafe(false)
                    .jpeg_set_out_colorspace(zune_core::colorspace::ColorSpace::RGB);
                let scalar = zune_jpeg::JpegDecoder::new_with_options(
                    zune_core::bytestream::ZCursor::new(&jpeg),
                    opts,
                )
                .decode()
                .unwrap();
                assert!(
                    ours.data == scalar,
                    "{} at quality {quality}",
                    png.display()
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 12);
    }

    fn spec() -> PreprocessSpec {
        PreprocessSpec {
            layout: Layout::Nchw,
            colour: Colour::Rgb,
            resize: ResizeMode::Stretch,
            size: [2, 1],
            scale: 1.0 / 255.0,
            mean: [0.5, 0.0, 0.0],
            std: [0.5, 1.0, 2.0],
            pad_value: 0,
            tile: None,
            formula: None,
        }
    }

    #[test]
    fn pixels_become_normalised_channels() {
        let img = RgbImage {
            width: 2,
            height: 1,
            data: vec![255, 0, 255, 0, 255, 51],
        };
        let t = spec().tensor(&img);
        // R: (1 − 0.5)/0.5 = 1, (0 − 0.5)/0.5 = −1; G: 0, 1; B: 0.5, (51/255)/2, in f32.
        let b = 51.0f32 * (1.0 / 255.0) / 2.0;
        assert_eq!(t, vec![1.0, -1.0, 0.0, 1.0, 0.5, b]);
        let bgr = PreprocessSpec {
            colour: Colour::Bgr,
            layout: Layout::Nhwc,
            ..spec()
        };
        let t = bgr.tensor(&img);
        // Pixel 0 in BGR order: B=255 → (1−0.5)/0.5, G=0 → 0, R=255 → 0.5.
        assert_eq!(&t[..3], &[1.0, 0.0, 0.5]);
    }

    #[test]
    fn letterbox_pads_the_short_side_and_tiles_cover_the_image() {
        let img = RgbImage {
            width: 4,
            height: 2,
            data: vec![200; 24],
        };
        let s = PreprocessSpec {
            size: [4, 4],
            resize: ResizeMode::Letterbox,
            mean: [0.0; 3],
            std: [1.0; 3],
            scale: 1.0,
            ..spec()
        };
        let t = s.tensor(&img);
        // Rows 1 and 2 hold the image, rows 0 and 3 the padding.
        assert_eq!(&t[..4], &[0.0; 4]);
        assert_eq!(&t[4..12], &[200.0; 8]);
        assert_eq!(&t[12..16], &[0.0; 4]);
        let tiled = PreprocessSpec {
            size: [2, 2],
            tile: Some(Tiling {
                size: 2,
                overlap: 0.0,
            }),
            ..s
        };
        assert_eq!(tiled.samples(&img).len(), 2);
        assert!(tiled.validate().is_ok());
        let bad = PreprocessSpec {
            size: [0, 2],
            ..spec()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("size 0×2"));
    }
}
