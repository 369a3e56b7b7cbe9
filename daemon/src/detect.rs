//! `mocap detect --images FILE... [--threshold T] [--min-area A] [--max-area A] [--no-split] [--json]`: marker blobs in images (PNG,
//! JPEG, PGM; 8 or 16 bit) with the engine's detector (`mocap_engine::detect`). With `--json`, one JSON
//! object per image per line: `{"image": PATH, "blobs": [{"x", "y", "area", "peak", "roundness",
//! "intensity"}, ...]}`; pixel-centre convention (as OpenCV), threshold in the image's own levels.

use std::path::PathBuf;

use mocap_engine::detect::{detect, Blob, DetectParams, Threshold};
use mocap_engine::image::GrayImage16;

/// One image's blobs.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ImageBlobs {
    /// The image.
    pub image: String,
    /// Its blobs, brightest first.
    pub blobs: Vec<Blob>,
}

/// Detect blobs in every image; the first unreadable image or bad option is an error naming it.
pub fn detect_images(
    images: &[PathBuf],
    threshold: Option<u16>,
    min_area: Option<u32>,
    max_area: Option<u32>,
    no_split: bool,
) -> Result<Vec<ImageBlobs>, String> {
    let mut params = DetectParams::default();
    if let Some(t) = threshold {
        params.threshold = Threshold::Fixed(t);
    }
    if let Some(a) = min_area {
        params.min_area = a;
    }
    if let Some(a) = max_area {
        params.max_area = a;
    }
    if params.min_area > params.max_area {
        return Err(format!("--min-area {} is above --max-area {}", params.min_area, params.max_area));
    }
    params.split_merged = !no_split;
    images
        .iter()
        .map(|path| {
            let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
            let img = GrayImage16::decode(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
            let mut blobs = detect(&img, &params, None, None).map_err(|e| format!("{}: {e}", path.display()))?;
            blobs.sort_by(|a, b| b.intensity.total_cmp(&a.intensity));
            Ok(ImageBlobs { image: path.display().to_string(), blobs })
        })
        .collect()
}
